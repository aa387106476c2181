"""Quaternion conversions: matrices, rotation vectors, the canonical sign, scalar-last order.

Non-unit input as in ``_quat``: ``to_matrix`` rotates by q / |q| and ``to_rotvec`` is
blind to the scale (both divide by the largest component first).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from ._numerics import prepare
from ._quat_raw import (
    canonicalize_raw,
    from_matrix_raw,
    from_rotvec_raw,
    rescaled,
    to_matrix_raw,
    to_rotvec_raw,
)
from ._typing import Float, Real


def to_matrix(q: Real[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 3 3"]:
    r"""Rotation matrix of a quaternion.

    R(q) = I + (2 / |q|^2) (w [v]x + [v]x^2), q = (w, v). For a unit quaternion this is
    the familiar I + 2 w [v]x + 2 [v]x^2; for any non-zero q it is the rotation of
    q / |q|, so the result is always a rotation (a zero quaternion gives NaN).

    Args:
        q: quaternions (w, x, y, z), shape (..., 4).

    Returns:
        Rotation matrices, shape (..., 3, 3).

    References:
        Solà 2017, "Quaternion kinematics for the error-state Kalman filter",
        arXiv:1711.02508, Eq. (115).

    Examples:
        >>> print(so3.quat.to_matrix(jnp.array([0.0, 0.0, 0.0, 2.0])))  # pi about z, |q| = 2
        [[-1.  0.  0.]
         [ 0. -1.  0.]
         [ 0.  0.  1.]]
    """
    (q,), dtype = prepare("quat.to_matrix", ("q", q, (4,)))
    return to_matrix_raw(rescaled(q)[0]).astype(dtype)


def from_matrix(R: Real[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch 4"]:
    r"""Unit quaternion of a rotation matrix, with w >= 0.

    Branchless Shepperd (1978) / Markley (2008): the four candidates 4 q_k q are the
    columns of the symmetric matrix N = 4 q q^T, formed from sums and differences of
    the entries of R; the column with the largest pivot 4 q_k^2 (s + tr R or
    s + 2 R_kk - tr R, s = |R|_F / sqrt(3) = 1) is normalised (one square root).
    Exact for 180-degree rotations (no division by a vanishing w).

    Matrices that are not rotations: a positive multiple c R gives the quaternion of R
    (to rounding); a slightly non-orthogonal M = R0 + E gives a unit quaternion within
    about |E| of that of the nearest rotation (use ``so3jax.project`` first if the
    nearest rotation itself is needed); det M <= 0 (a reflection, a singular matrix),
    which has no nearby rotation, gives NaN.
    ``log``, ``to_axis_angle`` and ``euler.from_matrix`` share this extraction.

    Args:
        R: rotation matrices, shape (..., 3, 3).

    Returns:
        Unit quaternions (w, x, y, z) with w >= 0, shape (..., 4).

    References:
        Markley 2008, "Unit quaternion from rotation matrix", J. Guidance 31(2).

    Examples:
        >>> R = jnp.diag(jnp.array([1.0, -1.0, -1.0]))  # 180 degrees about x: exact
        >>> print(so3.quat.from_matrix(R))
        [0. 1. 0. 0.]
    """
    (R,), dtype = prepare("quat.from_matrix", ("R", R, (3, 3)))
    return from_matrix_raw(R).astype(dtype)


def from_rotvec(w: Real[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 4"]:
    r"""Unit quaternion of a rotation vector: exp of the pure quaternion w/2.

    q = (cos(t/2), sin(t/2) w / t), t = |w|; smooth at w = 0 (Taylor branch).

    Args:
        w: rotation vectors, radians, shape (..., 3).

    Returns:
        Unit quaternions, shape (..., 4).

    Examples:
        >>> print(so3.quat.from_rotvec(jnp.array([jnp.pi, 0.0, 0.0])).round(4))
        [0. 1. 0. 0.]
    """
    (w,), dtype = prepare("quat.from_rotvec", ("w", w, (3,)))
    return from_rotvec_raw(w).astype(dtype)


def to_rotvec(q: Real[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 3"]:
    r"""Rotation vector of a quaternion, with norm in [0, pi]: 2 vec(log(q / |q|)).

    w = 2 atan2(|v|, |q_w|) sign(q_w) v / |v|: the shorter of q and -q, computed
    with ``atan2`` (accurate at 0 and at pi) and without dividing by |v|. At exactly
    pi (q_w = 0) the result is 2 atan2(|v|, 0) v / |v| = pi v / |v|.

    Args:
        q: non-zero quaternions (w, x, y, z), shape (..., 4); need not be unit.

    Returns:
        Rotation vectors, shape (..., 3).

    Examples:
        >>> q = jnp.array([-0.8, 0.0, 0.6, 0.0])  # w < 0: the shorter -q is used
        >>> print(so3.quat.to_rotvec(q).round(4))
        [ 0.     -1.287   0.    ]
    """
    (q,), dtype = prepare("quat.to_rotvec", ("q", q, (4,)))
    return to_rotvec_raw(rescaled(q)[0]).astype(dtype)


def canonicalize(q: Real[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    r"""The representative of {q, -q} with w >= 0.

    When w = 0 the first non-zero of x, y, z is made positive (scipy's
    ``canonical=True`` rule), so the result is unique for every rotation.

    Args:
        q: quaternions (w, x, y, z), shape (..., 4).

    Returns:
        q or -q, shape (..., 4).

    Examples:
        >>> q = jnp.array([[-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0]])
        >>> print(so3.quat.canonicalize(q))
        [[1. 0. 0. 0.]
         [0. 0. 1. 0.]]
    """
    (q,), dtype = prepare("quat.canonicalize", ("q", q, (4,)))
    return canonicalize_raw(q).astype(dtype)


def from_xyzw(q: Real[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    r"""Scalar-last (x, y, z, w) (scipy's default, ROS, Eigen storage) to (w, x, y, z).

    Args:
        q: quaternions (x, y, z, w), shape (..., 4).

    Returns:
        Quaternions (w, x, y, z), shape (..., 4).

    Examples:
        >>> print(so3.quat.from_xyzw(jnp.array([1.0, 2.0, 3.0, 4.0])))
        [4. 1. 2. 3.]
    """
    (q,), dtype = prepare("quat.from_xyzw", ("q", q, (4,)))
    return jnp.concatenate([q[..., 3:], q[..., :3]], axis=-1).astype(dtype)


def to_xyzw(q: Real[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    r"""(w, x, y, z) to scalar-last (x, y, z, w) (scipy's default, ROS, Eigen storage).

    Args:
        q: quaternions (w, x, y, z), shape (..., 4).

    Returns:
        Quaternions (x, y, z, w), shape (..., 4).

    Examples:
        >>> print(so3.quat.to_xyzw(jnp.array([4.0, 1.0, 2.0, 3.0])))
        [1. 2. 3. 4.]
    """
    (q,), dtype = prepare("quat.to_xyzw", ("q", q, (4,)))
    return jnp.concatenate([q[..., 1:], q[..., :1]], axis=-1).astype(dtype)
