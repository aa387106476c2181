r"""Quaternion algebra and conversions. Scalar first: q = (w, x, y, z) = w + xi + yj + zk.

i^2 = j^2 = k^2 = ijk = -1. A unit quaternion q = (cos(t/2), sin(t/2) n) is the rotation
by t about n; q and -q are the same rotation (the double cover).

The kernels (``_quat_raw``) work on prepared arrays and are shared with the matrix
code; the public functions here and in ``_quat_convert`` check and cast, then call them.

Non-unit input. ``to_matrix`` and ``apply`` rotate by q / |q| (the 2 / |q|^2 form), so
they always return a rotation and never scale; ``to_rotvec``, ``distance`` and
``slerp`` are blind to the scale of their inputs; ``multiply``, ``conjugate``,
``inverse``, ``norm``, ``exp`` and ``log`` are the plain algebra. The scale-blind
functions (and ``normalize``, ``inverse``, ``norm``, ``log``) divide by the largest
component first, so they are exact over the whole floating range (1e-30 to 1e30 in
float32, as ``hypot``); a zero, infinite or NaN quaternion, which is no rotation,
gives NaN.

Speed. ``multiply`` and ``apply`` are written out component by component (one fused,
memory-bound loop) behind ``lax.optimization_barrier`` on their inputs: without it, XLA
fuses a chain of such products into one expression and re-evaluates every
intermediate once per use, so the cost grows as 4^n with the chain length n.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike, DTypeLike

from ._numerics import default_float, prepare, safe_norm
from ._quat_raw import (
    apply_raw,
    conjugate_raw,
    distance_raw,
    exp_raw,
    log_raw,
    multiply_raw,
    random_raw,
    rescaled,
    slerp_raw,
)
from ._typing import Float, Real


def identity(shape: Sequence[int] = (), dtype: DTypeLike | None = None) -> Float[Array, "*shape 4"]:
    """The identity quaternion (1, 0, 0, 0), shape (*shape, 4).

    Args:
        shape: batch shape.
        dtype: floating dtype (default: JAX's default float).

    Returns:
        Quaternions, shape (*shape, 4).

    Examples:
        >>> print(so3.quat.identity())
        [1. 0. 0. 0.]
    """
    dtype = jnp.dtype(dtype) if dtype is not None else default_float()
    one = jnp.asarray([1.0, 0.0, 0.0, 0.0], dtype=dtype)
    return jnp.broadcast_to(one, (*tuple(shape), 4))


def multiply(
    p: Real[ArrayLike, "*#batch 4"], q: Real[ArrayLike, "*#batch 4"]
) -> Float[Array, "*batch 4"]:
    r"""Hamilton product.

    pq = (p0 q0 - p.q, p0 q + q0 p + p x q) for p = (p0, p), q = (q0, q), from
    i^2 = j^2 = k^2 = ijk = -1 (ij = k, jk = i, ki = j, ji = -k). Associative, not
    commutative, |pq| = |p| |q|; for unit quaternions R(pq) = R(p) R(q).

    Args:
        p, q: quaternions (w, x, y, z), shapes (..., 4) that broadcast.

    Returns:
        pq, shape (broadcast(...), 4).

    References:
        Solà 2017, "Quaternion kinematics for the error-state Kalman filter",
        arXiv:1711.02508, Eq. (12).

    Examples:
        >>> i, j = jnp.array([0.0, 1.0, 0.0, 0.0]), jnp.array([0.0, 0.0, 1.0, 0.0])
        >>> print(so3.quat.multiply(i, j), so3.quat.multiply(j, i))  # ij = k, ji = -k
        [0. 0. 0. 1.] [ 0.  0.  0. -1.]
    """
    (p, q), dtype = prepare("quat.multiply", ("p", p, (4,)), ("q", q, (4,)))
    return multiply_raw(p, q).astype(dtype)


def conjugate(q: Real[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    r"""Conjugate q* = (w, -v). (pq)* = q* p*; for a unit q it is the inverse rotation.

    Args:
        q: quaternions (w, x, y, z), shape (..., 4).

    Returns:
        q*, shape (..., 4).

    Examples:
        >>> print(so3.quat.conjugate(jnp.array([1.0, 2.0, 3.0, 4.0])))
        [ 1. -2. -3. -4.]
    """
    (q,), dtype = prepare("quat.conjugate", ("q", q, (4,)))
    return conjugate_raw(q).astype(dtype)


def inverse(q: Real[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    r"""Multiplicative inverse q^-1 = q* / |q|^2, so q q^-1 = q^-1 q = 1.

    Args:
        q: non-zero quaternions (w, x, y, z), shape (..., 4); zero gives NaN.

    Returns:
        q^-1, shape (..., 4).

    Examples:
        >>> q = jnp.array([1.0, 2.0, 3.0, 4.0])
        >>> print(so3.quat.multiply(q, so3.quat.inverse(q)).round(4))
        [1. 0. 0. 0.]
    """
    (q,), dtype = prepare("quat.inverse", ("q", q, (4,)))
    u, m = rescaled(q)
    return (conjugate_raw(u) / (m[..., None] * jnp.sum(u * u, axis=-1, keepdims=True))).astype(
        dtype
    )


def norm(q: Real[ArrayLike, "*batch 4"]) -> Float[Array, "*batch"]:
    r"""Norm |q| = sqrt(q q*) = sqrt(w^2 + x^2 + y^2 + z^2); its gradient at q = 0 is 0.

    Args:
        q: quaternions (w, x, y, z), shape (..., 4).

    Returns:
        |q|, shape (...).

    Examples:
        >>> print(so3.quat.norm(jnp.array([1.0, 2.0, 2.0, 4.0])))
        5.0
    """
    (q,), dtype = prepare("quat.norm", ("q", q, (4,)))
    m = jnp.max(jnp.abs(q), axis=-1)
    positive = m > 0  # False for NaN
    m_safe = jnp.where(positive, m, 1.0)
    n = m_safe * safe_norm(q / m_safe[..., None])
    # Inf anywhere: Inf (hypot's rule), also when another component is NaN.
    infinite = jnp.any(jnp.isinf(q), axis=-1)
    return jnp.where(infinite, jnp.inf, jnp.where(positive, n, 0.0 * m)).astype(dtype)


def normalize(q: Real[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    r"""Unit quaternion q / |q| (the same rotation). Zero gives NaN.

    Args:
        q: non-zero quaternions (w, x, y, z), shape (..., 4).

    Returns:
        q / |q|, shape (..., 4).

    Examples:
        >>> print(so3.quat.normalize(jnp.array([1.0, 2.0, 2.0, 4.0])))
        [0.2 0.4 0.4 0.8]
    """
    (q,), dtype = prepare("quat.normalize", ("q", q, (4,)))
    u, _ = rescaled(q)
    return (u * jax.lax.rsqrt(jnp.sum(u * u, axis=-1, keepdims=True))).astype(dtype)


def exp(q: Real[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    r"""Quaternion exponential exp(q) = sum_n q^n / n!.

    exp(a + v) = e^a (cos|v|, sin|v| v / |v|). Smooth at v = 0 (Taylor branch of
    sin t / t in t^2). exp of the pure quaternion (0, w/2) is ``from_rotvec(w)``.
    A scalar part of -Inf gives the zero quaternion, the limit (as ``np.exp(-inf)``).

    Args:
        q: quaternions (a, v), shape (..., 4).

    Returns:
        exp(q), shape (..., 4).

    References:
        Solà 2017, arXiv:1711.02508, Eq. (46)-(47).

    Examples:
        >>> print(so3.quat.exp(jnp.array([0.0, jnp.pi / 2, 0.0, 0.0])).round(4))  # e^(i pi/2) = i
        [0. 1. 0. 0.]
    """
    (q,), dtype = prepare("quat.exp", ("q", q, (4,)))
    return exp_raw(q).astype(dtype)


def log(q: Real[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    r"""Principal quaternion logarithm, the inverse of ``exp`` with |vector part| in [0, pi].

    log(q) = (ln|q|, atan2(|v|, w) v / |v|) for q = (w, v) != 0, computed without
    dividing by |v| (accurate at and near v = 0). For a negative real q (v = 0, w < 0)
    the axis is undefined; the result is (ln|w|, pi, 0, 0). The input is divided by its
    largest component first (no overflow of the squares); log(0) is NaN.

    Args:
        q: non-zero quaternions (w, x, y, z), shape (..., 4).

    Returns:
        log(q), shape (..., 4).

    References:
        Solà 2017, arXiv:1711.02508, Eq. (52)-(53).

    Examples:
        >>> print(so3.quat.log(jnp.array([0.0, 2.0, 0.0, 0.0])).round(4))  # ln 2 + i pi/2
        [0.6931 1.5708 0.     0.    ]
    """
    (q,), dtype = prepare("quat.log", ("q", q, (4,)))
    u, m = rescaled(q)
    # log(m u) = ln m + log(u): the vector part is blind to the scale.
    return log_raw(u).at[..., 0].add(jnp.log(m)).astype(dtype)


def apply(
    q: Real[ArrayLike, "*#batch 4"], v: Real[ArrayLike, "*#batch 3"]
) -> Float[Array, "*batch 3"]:
    r"""Rotate vectors: L_q(v) = q v q* for a unit q, i.e. ``to_matrix(q) @ v``.

    Computed as v + w t + u x t with t = (2 / |q|^2) u x v, q = (w, u): the seed's
    (q0^2 - |u|^2) v + 2 (u.v) u + 2 q0 (u x v) without forming two Hamilton products.
    A non-unit q rotates by q / |q| (like ``to_matrix``); lengths are never scaled.

    Args:
        q: non-zero quaternions (w, x, y, z), shape (..., 4).
        v: vectors, shape (..., 3); batch axes broadcast with q's.

    Returns:
        Rotated vectors, shape (broadcast(...), 3).

    References:
        Solà 2017, arXiv:1711.02508, Eq. (107).

    Examples:
        >>> q = so3.quat.from_rotvec(jnp.array([0.0, 0.0, jnp.pi / 2]))  # 90 degrees about z
        >>> print(so3.quat.apply(q, jnp.array([1.0, 0.0, 0.0])).round(4))
        [0. 1. 0.]
    """
    (q, v), dtype = prepare("quat.apply", ("q", q, (4,)), ("v", v, (3,)))
    return apply_raw(rescaled(q)[0], v).astype(dtype)


def slerp(
    q0: Real[ArrayLike, "*#batch 4"],
    q1: Real[ArrayLike, "*#batch 4"],
    t: Real[ArrayLike, "*#batch"],
) -> Float[Array, "*batch 4"]:
    r"""Spherical linear interpolation on the shorter arc.

    slerp(q0, q1, t) = q0 (q0* q1)^t with q1 replaced by -q1 when q0.q1 < 0; with
    (c, v) = q0* q1 (c >= 0), theta = atan2(|v|, c) and
    (q0* q1)^t = (cos(t theta), sin(t theta) v / |v|). sin(t theta) / |v| is written
    t (theta / |v|) sinc(t theta), so nearly equal endpoints are no 0/0, antipodal
    endpoints (the same rotation) give q0, and t outside [0, 1] extrapolates along
    the same great circle. The inputs are normalised first; the result is a unit
    quaternion, q0 / |q0| at t = 0 and +-q1 / |q1| at t = 1.

    Args:
        q0, q1: non-zero quaternions (w, x, y, z), shapes (..., 4).
        t: interpolation parameters, shape (...); broadcasts with the batch axes.

    Returns:
        Unit quaternions, shape (broadcast(...), 4).

    References:
        Shoemake 1985, "Animating rotation with quaternion curves", SIGGRAPH.

    Examples:
        >>> q0 = so3.quat.identity()
        >>> q1 = so3.quat.from_rotvec(jnp.array([0.0, 0.0, 1.0]))
        >>> print(so3.quat.to_rotvec(so3.quat.slerp(q0, q1, jnp.array([0.5, 2.0]))).round(4))
        [[0.  0.  0.5]
         [0.  0.  2. ]]
    """
    (q0, q1, t), dtype = prepare("quat.slerp", ("q0", q0, (4,)), ("q1", q1, (4,)), ("t", t, ()))
    return slerp_raw(rescaled(q0)[0], rescaled(q1)[0], t).astype(dtype)


def distance(
    q0: Real[ArrayLike, "*#batch 4"], q1: Real[ArrayLike, "*#batch 4"]
) -> Float[Array, "*batch"]:
    r"""Angle of the rotation between two quaternions, in [0, pi].

    theta = 2 atan2(|v|, |c|) with (c, v) = q0* q1: blind to the sign (and scale) of
    either input, and accurate for tiny angles (no arccos of c near 1). Equals
    ``so3jax.distance(to_matrix(q0), to_matrix(q1))``. The gradient at q0 = +-q1,
    where the angle is not differentiable, is 0.

    Args:
        q0, q1: non-zero quaternions (w, x, y, z), shapes (..., 4) that broadcast.

    Returns:
        Angles in radians, shape (broadcast(...)).

    Examples:
        >>> q = so3.quat.from_rotvec(jnp.array([0.0, 1e-7, 0.0]))
        >>> print((so3.quat.distance(q, -so3.quat.identity()) / 1e-7).round(4))  # sign-blind
        1.0
    """
    (q0, q1), dtype = prepare("quat.distance", ("q0", q0, (4,)), ("q1", q1, (4,)))
    return distance_raw(rescaled(q0)[0], rescaled(q1)[0]).astype(dtype)


def random(
    key: Array, shape: Sequence[int] = (), dtype: DTypeLike | None = None
) -> Float[Array, "*shape 4"]:
    r"""Haar-uniform random unit quaternions (Shoemake 1992), reproducible from ``key``.

    q = (sqrt(1 - u1) cos(2 pi u2), sqrt(1 - u1) sin(2 pi u2),
    sqrt(u1) cos(2 pi u3), sqrt(u1) sin(2 pi u3)), u ~ U[0, 1)^3.

    Args:
        key: a ``jax.random`` key.
        shape: batch shape.
        dtype: floating dtype (default: JAX's default float).

    Returns:
        Unit quaternions, shape (*shape, 4).

    References:
        Shoemake 1992, "Uniform random rotations", Graphics Gems III.

    Examples:
        >>> q = so3.quat.random(jax.random.key(0), (1000,))
        >>> print(q.shape, bool(jnp.allclose(so3.quat.norm(q), 1.0, atol=1e-6)))
        (1000, 4) True
    """
    dtype = jnp.dtype(dtype) if dtype is not None else default_float()
    return random_raw(key, tuple(shape), dtype).astype(dtype)
