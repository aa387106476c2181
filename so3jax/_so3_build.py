r"""Rotations from and to axis and angle, elementary rotations, the nearest rotation to a
matrix, the rotation test and random rotations.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike, DTypeLike

from ._numerics import (
    broadcast_batch,
    check_shape,
    compute_dtype,
    default_atol,
    default_float,
    float_dtype,
    prepare,
    safe_divide,
    safe_norm,
)
from ._polar import project_raw as _project_raw
from ._quat_raw import (
    from_matrix_fused_raw,
    random_raw,
    to_matrix_raw,
)
from ._so3 import (
    exp_raw,
)
from ._trig import atan2
from ._typing import Bool, Float, Real


def elementary_raw(axis: int, angle: Array) -> Array:
    """Counter-clockwise rotation by ``angle`` about coordinate axis ``axis``, (..., 3, 3)."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    one, zero = jnp.ones_like(angle), jnp.zeros_like(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    rows = [[zero, zero, zero] for _ in range(3)]
    rows[axis][axis] = one
    rows[i][i], rows[i][j] = c, -s
    rows[j][i], rows[j][j] = s, c
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def _axis_rotation(fn: str, a: ArrayLike, axis: int) -> Array:
    (a,), dtype = prepare(fn, ("angle", a, ()))
    return elementary_raw(axis, a).astype(dtype)


def rx(angle: Real[ArrayLike, "*batch"]) -> Float[Array, "*batch 3 3"]:
    """Counter-clockwise rotation about x: [[1, 0, 0], [0, c, -s], [0, s, c]], shape (..., 3, 3).

    Examples:
        >>> print(so3.rx(jnp.pi / 2).round(4))
        [[ 1.  0.  0.]
         [ 0.  0. -1.]
         [ 0.  1.  0.]]
    """
    return _axis_rotation("rx", angle, 0)


def ry(angle: Real[ArrayLike, "*batch"]) -> Float[Array, "*batch 3 3"]:
    """Counter-clockwise rotation about y: [[c, 0, s], [0, 1, 0], [-s, 0, c]], shape (..., 3, 3).

    Examples:
        >>> print(so3.ry(jnp.pi / 2).round(4))
        [[ 0.  0.  1.]
         [ 0.  1.  0.]
         [-1.  0.  0.]]
    """
    return _axis_rotation("ry", angle, 1)


def rz(angle: Real[ArrayLike, "*batch"]) -> Float[Array, "*batch 3 3"]:
    """Counter-clockwise rotation about z: [[c, -s, 0], [s, c, 0], [0, 0, 1]], shape (..., 3, 3).

    Examples:
        >>> print(so3.rz(jnp.pi / 2).round(4))
        [[ 0. -1.  0.]
         [ 1.  0.  0.]
         [ 0.  0.  1.]]
        >>> so3.rz(jnp.array([0.1, 0.2, 0.3])).shape
        (3, 3, 3)
    """
    return _axis_rotation("rz", angle, 2)


def from_axis_angle(
    axis: Real[ArrayLike, "*#batch 3"], angle: Real[ArrayLike, "*#batch"]
) -> Float[Array, "*#batch 3 3"]:
    r"""Rotation by ``angle`` about ``axis``: exp(angle * axis / |axis|).

    The axis is normalised here; a zero axis gives the identity.

    Args:
        axis: rotation axes, shape (..., 3).
        angle: angles in radians, shape (...); broadcasts with the axes' batch.

    Returns:
        Rotation matrices, shape (broadcast(...), 3, 3).

    Examples:
        >>> R = so3.from_axis_angle(jnp.array([0.0, 0.0, 2.0]), jnp.pi / 2)
        >>> print(so3.apply(R, jnp.array([1.0, 0.0, 0.0])).round(4))
        [0. 1. 0.]
    """
    (axis, angle), dtype = prepare("from_axis_angle", ("axis", axis, (3,)), ("angle", angle, ()))
    norm = safe_norm(axis, keepdims=True)
    unit = safe_divide(axis, norm, axis)
    unit, angle = broadcast_batch((unit, 1), (angle, 0))
    return exp_raw(angle[..., None] * unit).astype(dtype)


def to_axis_angle(
    R: Real[ArrayLike, "*batch 3 3"],
) -> tuple[Float[Array, "*batch 3"], Float[Array, "*batch"]]:
    r"""Unit axis and angle in [0, pi] of a rotation, from the quaternion (w, v) of R.

    angle = 2 atan2(|v|, w) (w >= 0), axis = v / |v|. At the identity the axis is
    undefined and (1, 0, 0) is returned; at angle pi the axis is defined up to sign.

    Args:
        R: rotation matrices, shape (..., 3, 3).

    Returns:
        (axis, angle): shapes (..., 3) and (...).

    Examples:
        >>> axis, angle = so3.to_axis_angle(so3.ry(0.7))
        >>> print(axis.round(4), angle.round(4))
        [0. 1. 0.] 0.7
    """
    (R,), dtype = prepare("to_axis_angle", ("R", R, (3, 3)))
    q = from_matrix_fused_raw(R)
    v = q[..., 1:]
    norm = safe_norm(v, keepdims=True)
    x_axis = jnp.zeros_like(v).at[..., 0].set(1.0)
    axis = safe_divide(v, norm, x_axis)
    angle = 2.0 * atan2(norm[..., 0], q[..., 0])
    return axis.astype(dtype), angle.astype(dtype)


def project(M: Real[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch 3 3"]:
    r"""Nearest rotation in the Frobenius norm (the 9D representation's mapping).

    The orthogonal Procrustes solution with the determinant fixed, R = U diag(1, 1,
    det(U V^T)) V^T for M = U S V^T, computed without an SVD: Horn's quaternion method,
    the top eigenvector of a symmetric 4x4 matrix in closed form (Newton on its
    characteristic quartic, then an adjugate column), all plain arithmetic that
    vectorises. Reflections (det M < 0) get the best rotation; rank 2 is unique and exact;
    rank 1 (M = s u v^T) returns one of the optimal rotations (R v = u); M = 0 returns the
    identity. A custom derivative (that of the polar factor) keeps the gradient finite at
    rotations, where the singular values repeat; it is singular only where the problem is
    (s_2 + det s_3 = 0).

    Args:
        M: matrices, shape (..., 3, 3).

    Returns:
        Rotation matrices, shape (..., 3, 3).

    References:
        Horn 1987, "Closed-form solution of absolute orientation using unit quaternions",
        JOSA A 4(4); Levinson et al. 2020, "An analysis of SVD for deep rotation
        estimation", NeurIPS; Higham 1986 (polar decomposition).

    Examples:
        >>> print(so3.log(so3.project(2.0 * so3.rz(0.3))).round(4))
        [0.  0.  0.3]
        >>> print(so3.is_rotation(so3.project(so3.rz(0.3) + 0.01)))
        True
    """
    (M,), dtype = prepare("project", ("M", M, (3, 3)))
    return _project_raw(M).astype(dtype)


def is_rotation(
    R: Real[ArrayLike, "*batch 3 3"], atol: float | None = None
) -> Bool[Array, "*batch"]:
    r"""Whether R is a rotation: max |R^T R - I| <= atol and |det R - 1| <= atol.

    Traceable (returns a boolean array; works under jit). NaN gives False.

    Args:
        R: matrices, shape (..., 3, 3).
        atol: tolerance; default sqrt(eps) of the dtype (3.5e-4 float32, 1.5e-8 float64).

    Returns:
        Booleans, shape (...).

    Examples:
        >>> print(so3.is_rotation(so3.rx(0.3)), so3.is_rotation(2.0 * so3.rx(0.3)))
        True False
    """
    R = jnp.asarray(R)
    check_shape("is_rotation", "R", R, (3, 3))
    dtype = float_dtype(R)
    R = R.astype(compute_dtype(dtype))
    tol = default_atol(dtype) if atol is None else atol
    gram = jnp.einsum("...ji,...jk->...ik", R, R)
    err = gram - jnp.broadcast_to(jnp.eye(3, dtype=R.dtype), gram.shape)
    orth = jnp.max(jnp.abs(err), axis=(-2, -1)) <= tol
    det = jnp.linalg.det(R)
    return orth & (jnp.abs(det - 1.0) <= tol)


def random(
    key: Array, shape: Sequence[int] = (), dtype: DTypeLike | None = None
) -> Float[Array, "*batch 3 3"]:
    r"""Haar-uniform random rotations, reproducible from ``key``.

    Shoemake's uniform unit quaternions mapped to matrices.

    Args:
        key: a ``jax.random`` key.
        shape: batch shape.
        dtype: floating dtype (default: JAX's default float).

    Returns:
        Rotation matrices, shape (*shape, 3, 3).

    References:
        Shoemake 1992, "Uniform random rotations", Graphics Gems III.

    Examples:
        >>> R = so3.random(jax.random.key(0), (4,))
        >>> print(R.shape, bool(so3.is_rotation(R).all()))
        (4, 3, 3) True
    """
    dtype = jnp.dtype(dtype) if dtype is not None else default_float()
    q = random_raw(key, tuple(shape), dtype)
    return to_matrix_raw(q).astype(dtype)
