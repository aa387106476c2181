r"""The reduction of rotations by finite sets (scipy's ``Rotation.reduce``).

q = l p r with l and r from two sets, chosen so that q has the smallest angle, by the
half-angle tangent of each candidate r l p.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Literal, overload

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from ._numerics import check_shape, eps, prepare
from ._quat_raw import from_matrix_raw, hamilton
from ._so3 import matmul_raw
from ._typing import Float, Real

# Candidates whose tan(theta/2) exceeds the best by at most this many eps times
# (1 + tan^2), i.e. whose angle is larger by at most twice as many eps, are tied; the
# first is taken. Pairs with the same product r l differ only by rounding.
_TIE_ULPS = 4.0


def _rotation_set(
    arg: str, X: ArrayLike | None, dtype: np.dtype
) -> tuple[Array | None, np.ndarray | None]:
    """The checked set cast to ``dtype``, and a numpy copy of it unless it is traced."""
    if X is None:
        return None, None
    try:
        X_np = np.asarray(X)
    except jax.errors.TracerArrayConversionError:
        X_np = None
    X = jnp.asarray(X)
    check_shape("reduce", arg, X, (3, 3))
    if jnp.issubdtype(X.dtype, jnp.complexfloating):
        raise ValueError(f"so3jax.reduce: expected {arg} to be real, got dtype {X.dtype}")
    if X.ndim != 3 or X.shape[0] < 1:
        raise ValueError(
            f"so3jax.reduce: expected {arg} of shape (k, 3, 3) with k >= 1, "
            f"got shape {tuple(X.shape)}"
        )
    return X.astype(dtype), (None if X_np is None else X_np.astype(dtype))


def _hamilton(p, q) -> tuple:
    """Components of the Hamilton product pq (numpy or JAX arrays of shape (..., 4))."""
    return hamilton([p[..., i] for i in range(4)], [q[..., i] for i in range(4)])


def _products(q_l, q_r, xp) -> tuple:
    """Components of r_j l_i, row i * k_r + j (numpy or jax.numpy as ``xp``)."""
    k_l, k_r = q_l.shape[0], q_r.shape[0]
    parts = _hamilton(
        xp.broadcast_to(q_r[None, :, :], (k_l, k_r, 4)),
        xp.broadcast_to(q_l[:, None, :], (k_l, k_r, 4)),
    )
    return tuple(c.reshape(k_l * k_r) for c in parts)


def _np_from_matrix(M: np.ndarray) -> np.ndarray:
    """Unit quaternions of float64 rotation matrices (k, 3, 3), largest pivot (Shepperd)."""
    d21, d02, d10 = M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]
    s01, s02, s12 = M[:, 0, 1] + M[:, 1, 0], M[:, 0, 2] + M[:, 2, 0], M[:, 1, 2] + M[:, 2, 1]
    r00, r11, r22 = M[:, 0, 0], M[:, 1, 1], M[:, 2, 2]
    columns = np.stack(
        [
            np.stack([1 + r00 + r11 + r22, d21, d02, d10], -1),
            np.stack([d21, 1 + r00 - r11 - r22, s01, s02], -1),
            np.stack([d02, s01, 1 - r00 + r11 - r22, s12], -1),
            np.stack([d10, s02, s12, 1 - r00 - r11 + r22], -1),
        ],
        1,
    )
    pivot = np.argmax(np.einsum("kii->ki", columns), axis=-1)
    q = columns[np.arange(M.shape[0]), pivot]
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


# Two pairs (i, j) whose products r_j l_i differ by at most this many ulp (the norm of
# the vector part of their quotient) are the same candidate.
_SAME_ULPS = 32.0


@lru_cache(maxsize=32)
def _unique_products(
    left: bytes | None, right: bytes | None, dtype: str
) -> tuple[np.ndarray, np.ndarray]:
    """The distinct products r_j l_i of two concrete sets, each with its first pair.

    For groups most pairs repeat a product (I x I: 3600 pairs, 60 products), so the
    per-rotation work shrinks by that factor.
    """
    tables = [
        np.eye(3)[None] if t is None else np.frombuffer(t, dtype=dtype).reshape(-1, 3, 3)
        for t in (left, right)
    ]
    q_l, q_r = (_np_from_matrix(t.astype(np.float64)) for t in tables)
    m = np.stack(_products(q_l, q_r, np), axis=-1)
    tol = _SAME_ULPS * float(jnp.finfo(dtype).eps)
    # Greedy: the first pair not yet matched starts a new product and takes its copies.
    keep, remaining = [], np.arange(m.shape[0])
    while remaining.size:
        a = remaining[0]
        keep.append(a)
        # Vector part of m_a* m_b: zero when b is the same rotation as a.
        vec = np.stack(_hamilton(m[a] * [1, -1, -1, -1], m[remaining])[1:], axis=-1)
        same = np.linalg.norm(vec, axis=-1) <= tol
        same[0] = True  # a itself, even if NaN
        remaining = remaining[~same]
    keep = np.array(keep)
    return m[keep], keep


_Reduced = tuple[Float[Array, "*batch 3 3"], Array | None, Array | None]


@overload
def reduce(
    R: Real[ArrayLike, "*batch 3 3"],
    left: Real[ArrayLike, "k_l 3 3"] | None = None,
    right: Real[ArrayLike, "k_r 3 3"] | None = None,
    return_indices: Literal[False] = False,
) -> Float[Array, "*batch 3 3"]: ...


@overload
def reduce(
    R: Real[ArrayLike, "*batch 3 3"],
    left: Real[ArrayLike, "k_l 3 3"] | None = None,
    right: Real[ArrayLike, "k_r 3 3"] | None = None,
    *,
    return_indices: Literal[True],
) -> _Reduced: ...


@overload
def reduce(
    R: Real[ArrayLike, "*batch 3 3"],
    left: Real[ArrayLike, "k_l 3 3"] | None = None,
    right: Real[ArrayLike, "k_r 3 3"] | None = None,
    return_indices: bool = False,
) -> Float[Array, "*batch 3 3"] | _Reduced: ...


def reduce(
    R: Real[ArrayLike, "*batch 3 3"],
    left: Real[ArrayLike, "k_l 3 3"] | None = None,
    right: Real[ArrayLike, "k_r 3 3"] | None = None,
    return_indices: bool = False,
) -> Float[Array, "*batch 3 3"] | _Reduced:
    r"""Reduce rotations by two sets of rotations, as scipy's ``Rotation.reduce``.

    Returns Q = L_i R R_j with L_i from ``left`` and R_j from ``right`` chosen so that Q
    has the smallest rotation angle. With the symmetry groups of two objects as
    ``left`` and ``right``, Q is the smallest rotation that aligns them. A missing set
    is the identity alone.

    The angle of l p r is that of the candidate n p, n = r l, and grows with
    tan^2(theta/2) = |v|^2 / w^2 of the quaternion n p = (w, v): the products n are
    formed once, then each rotation costs one quaternion product per candidate. The
    key keeps its relative precision at small angles and near pi (|w| alone cannot
    tell small angles apart: w = 1 - theta^2/8). When ``left`` and ``right`` are
    concrete arrays (not traced), the pairs that repeat a product are merged first,
    keeping the first pair: for two groups only their distinct products remain (I x I:
    60 candidates instead of 3600).

    Ties: among the candidates whose angle is within 8 eps of the smallest, the first
    pair in the order i * k_r + j is taken, as ``argmax`` does; this is the first
    optimal pair of exact arithmetic. Q is the matrix product of the chosen elements,
    so it is exact to rounding whichever pair wins; different optimal pairs give Q of
    the same angle but in general different Q (scipy breaks such ties by rounding).
    The choice is piecewise constant: gradients flow through the product, to R (and to
    traced ``left``/``right``). NaN in R gives NaN in Q (with the indices of the first
    pair).

    Args:
        R: rotation matrices, shape (..., 3, 3).
        left: rotations applied on the left, shape (k_l, 3, 3) (e.g.
            ``rotation_group``), or None. Cast to R's dtype.
        right: rotations applied on the right, shape (k_r, 3, 3), or None.
        return_indices: also return the indices of the chosen elements (static).

    Returns:
        Q, shape (..., 3, 3); with ``return_indices``, the tuple (Q, i, j) where i and j
        (integer arrays of R's batch shape) index ``left`` and ``right``, or are None
        where that set is None.

    Examples:
        >>> R = so3.rz(2.0)
        >>> Q, i, j = so3.reduce(R, left=so3.rotation_group("C4"), return_indices=True)
        >>> print(round(float(so3.distance(Q, so3.identity())), 4), int(i))
        0.4292 3
    """
    (R,), dtype = prepare("reduce", ("R", R, (3, 3)))
    L, L_np = _rotation_set("left", left, R.dtype)
    Rr, Rr_np = _rotation_set("right", right, R.dtype)
    if L is None and Rr is None:
        out = R.astype(dtype)
        return (out, None, None) if return_indices else out

    p = from_matrix_raw(jax.lax.stop_gradient(R))
    if (L_np is not None or L is None) and (Rr_np is not None or Rr is None):
        # Concrete sets (the usual case): merge the pairs that repeat a product.
        keys = (None if X is None else X.tobytes() for X in (L_np, Rr_np))
        n_np, pair_np = _unique_products(*keys, R.dtype.name)
        n, pair = jnp.asarray(n_np, dtype=R.dtype), jnp.asarray(pair_np)
        n_parts = tuple(n[:, c] for c in range(4))
    else:
        identity = jnp.eye(1, 4, dtype=R.dtype)
        q_l = identity if L is None else from_matrix_raw(jax.lax.stop_gradient(L))
        q_r = identity if Rr is None else from_matrix_raw(jax.lax.stop_gradient(Rr))
        n_parts, pair = _products(q_l, q_r, jnp), None

    # Candidate k is n_k p (the angle of l p r is that of r l p); its angle grows with
    # tan^2(theta/2) = |v|^2 / w^2, which keeps its relative precision at 0 and at pi
    # (|w| alone cannot resolve small angles: w = 1 - theta^2/8). Written out component
    # by component so that XLA fuses it into the reductions.
    batch = p.shape[:-1]
    k = n_parts[0].shape[0]
    shape = (*batch, k)
    w, x, y, z = hamilton(
        [jnp.broadcast_to(c, shape) for c in n_parts],
        [jnp.broadcast_to(p[..., c, None], shape) for c in range(4)],
    )
    key = (x * x + y * y + z * z) / (w * w)
    best = jnp.min(key, axis=-1, keepdims=True)
    # tan(theta/2) within _TIE_ULPS eps (1 + tan^2) of the best's
    slack = jnp.sqrt(best) + _TIE_ULPS * eps(key) * (1.0 + best)
    index = jnp.argmax(key <= slack * slack, axis=-1)
    if pair is not None:
        index = pair[index]
    k_r = 1 if Rr is None else Rr.shape[0]
    i, j = index // k_r, index % k_r

    Q = R
    if L is not None:
        Q = matmul_raw(L[i], Q)
    if Rr is not None:
        Q = matmul_raw(Q, Rr[j])
    Q = Q.astype(dtype)
    if not return_indices:
        return Q
    return Q, (i if L is not None else None), (j if Rr is not None else None)
