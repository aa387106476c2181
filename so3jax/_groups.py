r"""Finite rotation groups and the reduction of rotations by them.

``rotation_group`` builds the cyclic, dihedral, tetrahedral, octahedral and icosahedral
groups as rotation matrices, in scipy's orientation (``Rotation.create_group``), from
exact closed forms: the entries of T, O and I are evaluated in exact arithmetic (Q(sqrt 5)
for the golden ratio) and rounded once; those of C_n and D_n are cos and sin of 2 pi k / n
after reduction to the first octant, with the exact values of 0, 30 and 45 degrees.

``reduce`` is scipy's ``Rotation.reduce``: q = l p r with l and r from two sets, chosen
so that q has the smallest angle, by the half-angle tangent of each candidate r l p.
"""

from __future__ import annotations

import itertools
import math
import re
from fractions import Fraction
from functools import lru_cache
from typing import Literal, NamedTuple, overload

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike, DTypeLike

from ._numerics import check_shape, default_float, eps, prepare
from ._quat import from_matrix_raw
from ._so3 import matmul_raw
from ._typing import Float, Real

# ---------------------------------------------------------------------------
# Exact construction (numpy float64, at trace time)
# ---------------------------------------------------------------------------

# sqrt(5) to 2^-200, so that an exact a + b sqrt(5) rounds correctly to float64.
_SQRT5 = Fraction(math.isqrt(5 << 400), 1 << 200)


class _Q5(NamedTuple):
    """a + b sqrt(5) with rational a, b."""

    a: Fraction
    b: Fraction

    def __add__(self, o):  # type: ignore[override]
        return _Q5(self.a + o.a, self.b + o.b)

    def __sub__(self, o):
        return _Q5(self.a - o.a, self.b - o.b)

    def __mul__(self, o):  # type: ignore[override]
        return _Q5(self.a * o.a + 5 * self.b * o.b, self.a * o.b + self.b * o.a)

    def __neg__(self):
        return _Q5(-self.a, -self.b)

    def __float__(self) -> float:
        return float(self.a + self.b * _SQRT5)


def _q5(a: int | Fraction, b: int | Fraction = 0) -> _Q5:
    return _Q5(Fraction(a), Fraction(b))


def _exact_matrix(u: tuple[_Q5, ...], scale_sq: Fraction) -> list[list[float]]:
    """Rotation matrix of the unit quaternion s u (wxyz) with s^2 = ``scale_sq``.

    The homogeneous quadratic form, so no "1 - 2(...)" rounding; each entry rounded once.
    """
    w, x, y, z = u
    two = _q5(2)
    rows = [
        [w * w + x * x - y * y - z * z, two * (x * y - w * z), two * (x * z + w * y)],
        [two * (x * y + w * z), w * w - x * x + y * y - z * z, two * (y * z - w * x)],
        [two * (x * z - w * y), two * (y * z + w * x), w * w - x * x - y * y + z * z],
    ]
    s = _q5(scale_sq)
    return [[float(s * e) for e in row] for row in rows]


def _tetrahedral_quats() -> list[tuple[tuple[_Q5, ...], Fraction]]:
    """Identity, pi about x, y, z, then the 8 thirds of a turn about the cube diagonals."""
    one, zero = _q5(1), _q5(0)
    units = [tuple(one if i == j else zero for j in range(4)) for i in range(4)]
    out = [(u, Fraction(1)) for u in units]
    for signs in itertools.product((1, -1), repeat=3):
        out.append(((one, *(_q5(s) for s in signs)), Fraction(1, 4)))
    return out


def _octahedral_extra() -> list[tuple[tuple[_Q5, ...], Fraction]]:
    """Quarter turns about the axes and half turns about the edge midpoints: (e_i +- e_j)/sqrt 2."""
    out = []
    for i, j in itertools.combinations(range(4), 2):
        for s in (1, -1):
            u = [_q5(0)] * 4
            u[i], u[j] = _q5(1), _q5(s)
            out.append((tuple(u), Fraction(1, 2)))
    return out


def _is_even(perm: tuple[int, ...]) -> bool:
    inversions = sum(perm[i] > perm[j] for i in range(4) for j in range(i + 1, 4))
    return inversions % 2 == 0


def _icosahedral_extra() -> list[tuple[tuple[_Q5, ...], Fraction]]:
    """The 48 rotations whose quaternions are even permutations of (1/2, 1/(2 phi), phi/2, 0)
    with any signs, the permutations taken in scipy's xyzw storage order."""
    quarter = Fraction(1, 4)
    # 1/2, 1/(2 phi) = (sqrt 5 - 1)/4, phi/2 = (sqrt 5 + 1)/4
    half, b, c = _q5(Fraction(1, 2)), _q5(-quarter, quarter), _q5(quarter, quarter)
    base = (half, b, c, _q5(0))  # x, y, z, w
    seen, out = set(), []
    for perm in itertools.permutations(range(4)):
        if not _is_even(perm):
            continue
        xyzw = [base[k] for k in perm]
        for signs in itertools.product((1, -1), repeat=3):
            it = iter(signs)
            xyzw_s = [e if e == _q5(0) else (e if next(it) > 0 else -e) for e in xyzw]
            u = (xyzw_s[3], *xyzw_s[:3])
            first = next(e for e in u if e != _q5(0))
            if float(first) < 0:  # q and -q: keep one
                u = tuple(-e for e in u)
            if u not in seen:
                seen.add(u)
                out.append((u, Fraction(1)))
    return out


def _cos_sin_turn(k: int, n: int) -> tuple[float, float]:
    """cos and sin of 2 pi k / n, reduced to [0, pi/4] by symmetry so each is rounded once."""
    f = Fraction(k % n, n)
    sin_sign = cos_sign = 1.0
    swap = False
    if f > Fraction(1, 2):
        f, sin_sign = 1 - f, -1.0
    if f > Fraction(1, 4):
        f, cos_sign = Fraction(1, 2) - f, -1.0
    if f > Fraction(1, 8):
        f, swap = Fraction(1, 4) - f, True
    if f == 0:
        c, s = 1.0, 0.0
    elif f == Fraction(1, 8):
        c = s = math.sqrt(0.5)
    elif f == Fraction(1, 12):
        c, s = math.sqrt(3.0) / 2, 0.5
    else:
        c, s = math.cos(2 * math.pi * float(f)), math.sin(2 * math.pi * float(f))
    if swap:
        c, s = s, c
    return cos_sign * c, sin_sign * s


def _planar(axis: int, c: float, s: float, flip: bool) -> np.ndarray:
    """[[c, -s], [s, c]] (or the half turn [[c, s], [s, -c]] if ``flip``) in the plane
    (e_{a+1}, e_{a+2}), and 1 (or -1) along e_a."""
    e1, e2 = (axis + 1) % 3, (axis + 2) % 3
    M = np.zeros((3, 3))
    M[axis, axis] = -1.0 if flip else 1.0
    M[e1, e1], M[e2, e2] = c, (-c if flip else c)
    M[e1, e2], M[e2, e1] = (s if flip else -s), s
    return M


_NAME = re.compile(r"([CD])([0-9]+)")
_FN = "rotation_group"


@lru_cache(maxsize=64)
def _group_table(name: str, axis: int) -> np.ndarray:
    if name in ("T", "O", "I"):
        quats = _tetrahedral_quats()
        if name == "O":
            quats += _octahedral_extra()
        elif name == "I":
            quats += _icosahedral_extra()
        table = np.array([_exact_matrix(u, s) for u, s in quats])
    else:
        kind, n = name[0], int(name[1:])
        turns = [_cos_sin_turn(k, n) for k in range(n)]
        mats = [_planar(axis, c, s, flip=False) for c, s in turns]
        if kind == "D":
            # Half turns about cos(pi k / n) e_{a+1} + sin(pi k / n) e_{a+2}: their
            # matrices hold cos and sin of the double angle 2 pi k / n.
            mats += [_planar(axis, c, s, flip=True) for c, s in turns]
        table = np.stack(mats)
    table.setflags(write=False)
    return table


def rotation_group(
    name: str, axis: str = "z", dtype: DTypeLike | None = None
) -> Float[Array, "k 3 3"]:
    r"""The rotations of a finite rotation group, as scipy's ``Rotation.create_group``.

    "C<n>": the n turns 2 pi j / n about ``axis`` (cyclic, n elements). "D<n>": those
    and the n half turns about cos(pi j / n) e_1 + sin(pi j / n) e_2 (dihedral, 2n
    elements), where (e_1, e_2) follows ``axis`` cyclically (y, z for x; z, x for y;
    x, y for z). "T", "O", "I": the rotations of the tetrahedron (12), cube (24) and
    icosahedron (60) in scipy's orientation: T and O map the coordinate axes onto
    themselves (their matrices are signed permutations), and I contains T. ``axis`` is
    ignored for T, O and I.

    The entries are exact to rounding (closed forms, the golden ratio for I, evaluated
    in float64 and cast once). The identity comes first; the order of the others is
    fixed but not scipy's.

    Args:
        name: "C<n>" or "D<n>" with an integer n >= 1, or "T", "O" or "I" (static).
        axis: the n-fold axis of C<n> and D<n>: "x", "y" or "z" (either case).
        dtype: floating dtype of the result (default: JAX's default float).

    Returns:
        The group's rotation matrices, shape (k, 3, 3).

    Raises:
        ValueError: for an unknown name, n < 1, an axis other than x, y, z, or a
            non-floating dtype.

    Examples:
        >>> so3.rotation_group("O").shape
        (24, 3, 3)
        >>> print(so3.rotation_group("C4", axis="x")[1].round(4))
        [[ 1.  0.  0.]
         [ 0.  0. -1.]
         [ 0.  1.  0.]]
    """
    if not isinstance(name, str):
        raise ValueError(f"so3jax.{_FN}: name must be a string, got {name!r}")
    match = _NAME.fullmatch(name)
    if name not in ("T", "O", "I") and match is None:
        raise ValueError(
            f"so3jax.{_FN}: name must be 'C<n>', 'D<n>' (integer n >= 1), 'T', 'O' or 'I', "
            f"got {name!r}"
        )
    if match is not None and int(match.group(2)) < 1:
        raise ValueError(f"so3jax.{_FN}: name {name!r}: the order n must be >= 1")
    if not isinstance(axis, str) or axis.lower() not in ("x", "y", "z"):
        raise ValueError(f"so3jax.{_FN}: axis must be 'x', 'y' or 'z', got {axis!r}")
    dtype = jnp.dtype(dtype) if dtype is not None else default_float()
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"so3jax.{_FN}: dtype must be a floating dtype, got {dtype}")
    if match is not None:
        name = f"{match.group(1)}{int(match.group(2))}"  # "C04" is C4
    return jnp.asarray(_group_table(name, "xyz".index(axis.lower())), dtype=dtype)


# ---------------------------------------------------------------------------
# Reduction
# ---------------------------------------------------------------------------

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
    return _hamilton_parts([p[..., i] for i in range(4)], [q[..., i] for i in range(4)])


def _hamilton_parts(p, q) -> tuple:
    """Components of pq from the components of p and q."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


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
    w, x, y, z = _hamilton_parts(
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
