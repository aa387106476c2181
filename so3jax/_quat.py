"""Quaternion algebra and conversions. Scalar first: q = (w, x, y, z) = w + xi + yj + zk.

The ``*_raw`` functions work on prepared arrays (checked, cast) and are shared with
the matrix code; the public functions check and cast, then call them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from ._coeffs import atan_ratio, cos_half, sinc_half
from ._numerics import compute_dtype, default_float, prepare

# ---------------------------------------------------------------------------
# Raw kernels (no checks)
# ---------------------------------------------------------------------------


def to_matrix_raw(q: Array) -> Array:
    """Rotation matrix of a (not necessarily unit) quaternion, the 2/|q|^2 form."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    s = 2.0 / (w * w + x * x + y * y + z * z)
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    return jnp.stack(
        [
            jnp.stack([1.0 - (yy + zz), xy - wz, xz + wy], axis=-1),
            jnp.stack([xy + wz, 1.0 - (xx + zz), yz - wx], axis=-1),
            jnp.stack([xz - wy, yz + wx, 1.0 - (xx + yy)], axis=-1),
        ],
        axis=-2,
    )


def from_matrix_raw(R: Array) -> Array:
    """Branchless Shepperd/Markley matrix -> unit quaternion with w >= 0.

    All four candidates 4 q_k q (k = w, x, y, z) are formed; the one with the largest
    pivot 4 q_k^2 is the best conditioned and is normalised (one square root).
    """
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    t0 = 1.0 + r00 + r11 + r22
    t1 = 1.0 + r00 - r11 - r22
    t2 = 1.0 - r00 + r11 - r22
    t3 = 1.0 - r00 - r11 + r22
    d21, d02, d10 = r21 - r12, r02 - r20, r10 - r01
    s01, s02, s12 = r01 + r10, r02 + r20, r12 + r21
    c0 = jnp.stack([t0, d21, d02, d10], axis=-1)
    c1 = jnp.stack([d21, t1, s01, s02], axis=-1)
    c2 = jnp.stack([d02, s01, t2, s12], axis=-1)
    c3 = jnp.stack([d10, s02, s12, t3], axis=-1)
    pivot = jnp.argmax(jnp.stack([t0, t1, t2, t3], axis=-1), axis=-1)[..., None]
    cand = jnp.where(pivot == 0, c0, jnp.where(pivot == 1, c1, jnp.where(pivot == 2, c2, c3)))
    # The sign of w is fixed to be >= 0 (sign of the w entry of the candidate).
    sign = jnp.where(cand[..., :1] < 0, -1.0, 1.0)
    return cand * (sign * jax.lax.rsqrt(jnp.sum(cand * cand, axis=-1, keepdims=True)))


def from_rotvec_raw(w: Array) -> Array:
    """exp of the pure quaternion w/2: (cos(t/2), sin(t/2) w / t), t = |w|."""
    theta_sq = jnp.sum(w * w, axis=-1)
    return jnp.concatenate(
        [cos_half(theta_sq)[..., None], sinc_half(theta_sq)[..., None] * w], axis=-1
    )


def to_rotvec_raw(q: Array) -> Array:
    """Rotation vector of a non-zero quaternion, norm in [0, pi] (the shorter of q, -q)."""
    q = jnp.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    ratio = atan_ratio(jnp.sum(v * v, axis=-1), q[..., 0])
    return (2.0 * ratio)[..., None] * v


def random_raw(key: Array, shape: tuple[int, ...], dtype) -> Array:
    """Shoemake's uniform unit quaternions, canonical sign not enforced."""
    u = jax.random.uniform(key, (*shape, 3), dtype=compute_dtype(dtype))
    u1, u2, u3 = u[..., 0], 2.0 * math.pi * u[..., 1], 2.0 * math.pi * u[..., 2]
    a, b = jnp.sqrt(1.0 - u1), jnp.sqrt(u1)
    return jnp.stack(
        [a * jnp.cos(u2), a * jnp.sin(u2), b * jnp.cos(u3), b * jnp.sin(u3)], axis=-1
    )


# ---------------------------------------------------------------------------
# Public functions
# ---------------------------------------------------------------------------


def to_matrix(q: ArrayLike) -> Array:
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
    """
    (q,), dtype = prepare("quat.to_matrix", ("q", q, (4,)))
    return to_matrix_raw(q).astype(dtype)


def from_matrix(R: ArrayLike) -> Array:
    r"""Unit quaternion of a rotation matrix, with w >= 0.

    Branchless Shepperd (1978) / Markley (2008): the four candidates 4 q_k q are
    formed from sums and differences of the entries, the one with the largest pivot
    4 q_k^2 (out of 1 + tr R and 1 + 2 R_kk - tr R) is normalised. Exact for
    180-degree rotations (no division by a vanishing w). For a slightly
    non-orthogonal R the result is the normalised best candidate: a unit quaternion
    within O(|R^T R - I|) of the nearest rotation's; use ``so3jax.project`` first if
    the nearest rotation is what you need.

    Args:
        R: rotation matrices, shape (..., 3, 3).

    Returns:
        Unit quaternions (w, x, y, z) with w >= 0, shape (..., 4).

    References:
        Markley 2008, "Unit quaternion from rotation matrix", J. Guidance 31(2).
    """
    (R,), dtype = prepare("quat.from_matrix", ("R", R, (3, 3)))
    return from_matrix_raw(R).astype(dtype)


def from_rotvec(w: ArrayLike) -> Array:
    r"""Unit quaternion of a rotation vector: exp of the pure quaternion w/2.

    q = (cos(t/2), sin(t/2) w / t), t = |w|; smooth at w = 0 (Taylor branch).

    Args:
        w: rotation vectors, radians, shape (..., 3).

    Returns:
        Unit quaternions, shape (..., 4).
    """
    (w,), dtype = prepare("quat.from_rotvec", ("w", w, (3,)))
    return from_rotvec_raw(w).astype(dtype)


def to_rotvec(q: ArrayLike) -> Array:
    r"""Rotation vector of a quaternion, with norm in [0, pi].

    w = 2 atan2(|v|, |q_w|) sign(q_w) v / |v|: the shorter of q and -q, computed
    with ``atan2`` (accurate at 0 and at pi) and without dividing by |v|.

    Args:
        q: non-zero quaternions (w, x, y, z), shape (..., 4); need not be unit.

    Returns:
        Rotation vectors, shape (..., 3).
    """
    (q,), dtype = prepare("quat.to_rotvec", ("q", q, (4,)))
    return to_rotvec_raw(q).astype(dtype)


def random(key: Array, shape: Sequence[int] = (), dtype=None) -> Array:
    r"""Haar-uniform random unit quaternions (Shoemake 1992), reproducible from ``key``.

    q = (sqrt(1 - u1) cos(2 pi u2), sqrt(1 - u1) sin(2 pi u2),
    sqrt(u1) cos(2 pi u3), sqrt(u1) sin(2 pi u3)), u ~ U[0, 1)^3.

    Args:
        key: a ``jax.random`` key.
        shape: batch shape.
        dtype: floating dtype (default: JAX's default float).

    Returns:
        Unit quaternions, shape (*shape, 4).
    """
    dtype = jnp.dtype(dtype) if dtype is not None else default_float()
    return random_raw(key, tuple(shape), dtype).astype(dtype)
