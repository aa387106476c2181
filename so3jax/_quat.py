r"""Quaternion algebra and conversions. Scalar first: q = (w, x, y, z) = w + xi + yj + zk.

i^2 = j^2 = k^2 = ijk = -1. A unit quaternion q = (cos(t/2), sin(t/2) n) is the rotation
by t about n; q and -q are the same rotation (the double cover).

The ``*_raw`` functions work on prepared arrays (checked, cast) and are shared with
the matrix code; the public functions check and cast, then call them.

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

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike, DTypeLike

from ._coeffs import atan_ratio, cos_from_sq, cos_half, sinc, sinc_half
from ._numerics import broadcast_batch, compute_dtype, default_float, prepare, safe_norm
from ._trig import atan2
from ._typing import Float, Real

# ---------------------------------------------------------------------------
# Raw kernels (no checks)
# ---------------------------------------------------------------------------


def rescaled(q: Array) -> tuple[Array, Array]:
    """q / max_i |q_i| and max_i |q_i|, so that squares neither overflow nor underflow.

    For the scale-blind functions (as ``hypot`` scales by its larger argument). Zero,
    Inf and NaN give NaN components (0 / 0, Inf / Inf): no rotation is defined.
    """
    m = jnp.max(jnp.abs(q), axis=-1, keepdims=True)
    return q * (1.0 / m), m[..., 0]


def _parts(x: Array) -> list[Array]:
    """The components along the last axis, as arrays of the batch shape."""
    return [x[..., i] for i in range(x.shape[-1])]


def _pack(*parts: Array) -> Array:
    return jnp.stack(parts, axis=-1)


# The kernels below work on components (arrays of the batch shape) and stack once at
# the end: XLA fuses them into one loop, while a reduction over the last axis or a
# scale read from one entry of a stacked array splits or serialises that loop.


def _hamilton(pw, px, py, pz, qw, qx, qy, qz):
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def multiply_raw(p: Array, q: Array) -> Array:
    """Hamilton product pq = (p0 q0 - p.q, p0 q + q0 p + p x q), broadcast batch axes."""
    # The barrier keeps a chain of products from being fused into one 4^n expression.
    p, q = jax.lax.optimization_barrier((p, q))
    p, q = broadcast_batch((p, 1), (q, 1))
    return _pack(*_hamilton(*_parts(p), *_parts(q)))


def conjugate_raw(q: Array) -> Array:
    return jnp.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def apply_raw(q: Array, v: Array) -> Array:
    """q v q* / |q|^2 as v + w t + u x t with t = (2 / |q|^2) u x v, q = (w, u)."""
    q, v = jax.lax.optimization_barrier((q, v))
    q, v = broadcast_batch((q, 1), (v, 1))
    w, x, y, z = _parts(q)
    a, b, c = _parts(v)
    s = 2.0 / (w * w + x * x + y * y + z * z)
    tx, ty, tz = s * (y * c - z * b), s * (z * a - x * c), s * (x * b - y * a)
    return _pack(
        a + w * tx + (y * tz - z * ty),
        b + w * ty + (z * tx - x * tz),
        c + w * tz + (x * ty - y * tx),
    )


def to_matrix_raw(q: Array) -> Array:
    """Rotation matrix of a (not necessarily unit) quaternion, the 2/|q|^2 form."""
    w, x, y, z = _parts(q)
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


def _shepperd(R: Array):
    """The columns of N = s I + 3 K(R) (= 4 q q^T for a rotation) and the largest pivot.

    K is Bar-Itzhack's symmetric 4x4 matrix, linear in R; s = |R|_F / sqrt(3) (1 for a
    rotation) in place of Shepperd's constant 1 makes the columns blind to a positive
    scale of R. The comparisons need no s: it is common to the four pivots.
    """
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    # Written out: a reduction over the two matrix axes would be a loop of its own.
    frob_sq = sum(e * e for e in (r00, r01, r02, r10, r11, r12, r20, r21, r22))
    s = jnp.sqrt(frob_sq * (1.0 / 3.0))
    t0 = s + r00 + r11 + r22
    t1 = s + r00 - r11 - r22
    t2 = s - r00 + r11 - r22
    t3 = s - r00 - r11 + r22
    d21, d02, d10 = r21 - r12, r02 - r20, r10 - r01
    s01, s02, s12 = r01 + r10, r02 + r20, r12 + r21
    columns = [(t0, d21, d02, d10), (d21, t1, s01, s02), (d02, s01, t2, s12), (d10, s02, s12, t3)]
    # The largest pivot, by comparisons (elementwise; argmax would split the loop).
    choice = (t0 >= t1, t2 >= t3, jnp.maximum(t0, t1) >= jnp.maximum(t2, t3))
    return columns, choice


def _pick(choice, k0, k1, k2, k3):
    first, second, pair = choice
    return jnp.where(pair, jnp.where(first, k0, k1), jnp.where(second, k2, k3))


def _proper(R: Array) -> Array:
    """det R > 0 (False for NaN): a rotation up to scale and small errors."""
    det = (
        R[..., 0, 0] * (R[..., 1, 1] * R[..., 2, 2] - R[..., 1, 2] * R[..., 2, 1])
        - R[..., 0, 1] * (R[..., 1, 0] * R[..., 2, 2] - R[..., 1, 2] * R[..., 2, 0])
        + R[..., 0, 2] * (R[..., 1, 0] * R[..., 2, 1] - R[..., 1, 1] * R[..., 2, 0])
    )
    return det > 0


def from_matrix_raw(R: Array) -> Array:
    """Matrix -> unit quaternion with w >= 0: the largest-pivot column, normalised.

    All four candidate columns are formed and the chosen one is scaled by one factor
    per rotation (its sign for w >= 0, NaN where det R <= 0): stacked candidates and a
    broadcast factor keep XLA's loop from recomputing the choice per component.
    """
    columns, choice = _shepperd(R)
    cand = _pick(tuple(b[..., None] for b in choice), *(_pack(*col) for col in columns))
    norm_sq = _pick(choice, *(sum(e * e for e in col) for col in columns))
    sign = jnp.where(_pick(choice, *(col[0] for col in columns)) < 0, -1.0, 1.0)
    scale = jnp.where(_proper(R), sign * jax.lax.rsqrt(norm_sq), jnp.nan)
    return cand * scale[..., None]


def from_matrix_fused_raw(R: Array) -> Array:
    """``from_matrix_raw`` built component by component for larger kernels.

    Inside ``to_axis_angle`` or the means XLA fuses these components into the consumer's
    loop; ``from_matrix_raw``'s stacked candidates are faster alone.
    """
    w, x, y, z = _column(R)
    scale = jax.lax.rsqrt(w * w + x * x + y * y + z * z)
    scale = jnp.where(w < 0, -scale, scale)
    return _pack(w * scale, x * scale, y * scale, z * scale)


def _column(R: Array) -> list[Array]:
    """The largest-pivot column of N, NaN where det R <= 0."""
    columns, choice = _shepperd(R)
    proper = _proper(R)
    return [
        jnp.where(proper, _pick(choice, *(col[i] for col in columns)), jnp.nan) for i in range(4)
    ]


def from_matrix_unnormalized_raw(R: Array) -> Array:
    """The chosen column (any sign and scale, NaN where det R <= 0): for scale-blind consumers.

    ``to_rotvec_raw`` is blind to the scale and sign of its input, so ``log`` skips the
    normalisation (an rsqrt whose four users would split XLA's loop in two).
    """
    return _pack(*_column(R))


def exp_raw(q: Array) -> Array:
    """e^a (cos|v|, sin|v| v / |v|) for q = (a, v); smooth at v = 0."""
    a, x, y, z = _parts(q)
    t_sq = x * x + y * y + z * z
    scale = jnp.exp(a)
    k = scale * sinc(t_sq)
    return _pack(scale * cos_from_sq(t_sq), k * x, k * y, k * z)


def log_raw(q: Array) -> Array:
    """(ln|q|, atan2(|v|, w) v / |v|); a negative real q gets the vector part (pi, 0, 0)."""
    w, x, y, z = _parts(q)
    s_sq = x * x + y * y + z * z
    negative_real = (s_sq == 0) & (w < 0)
    ratio = atan_ratio(jnp.where(negative_real, 1.0, s_sq), jnp.where(negative_real, 1.0, w))
    vx = jnp.where(negative_real, math.pi, ratio * x)
    return _pack(0.5 * jnp.log(w * w + s_sq), vx, ratio * y, ratio * z)


def from_rotvec_raw(w: Array) -> Array:
    """exp of the pure quaternion w/2: (cos(t/2), sin(t/2) w / t), t = |w|."""
    x, y, z = _parts(w)
    theta_sq = x * x + y * y + z * z
    k = sinc_half(theta_sq)
    return _pack(cos_half(theta_sq), k * x, k * y, k * z)


def to_rotvec_raw(q: Array) -> Array:
    """Rotation vector of a non-zero quaternion, norm in [0, pi] (the shorter of q, -q)."""
    w, x, y, z = _parts(q)
    # atan2(|v|, |w|) sign(w) v / |v|: the sign goes into the scalar factor.
    k = 2.0 * atan_ratio(x * x + y * y + z * z, jnp.abs(w))
    k = jnp.where(w < 0, -k, k)
    # A broadcast, not three products: XLA then computes k once per rotation instead of
    # fusing the arctangent into each of the three output components.
    return k[..., None] * q[..., 1:]


def canonicalize_raw(q: Array) -> Array:
    """q or -q, whichever has its first non-zero component (in w, x, y, z order) positive."""
    w, x, y, z = _parts(q)
    lead = jnp.where(w != 0, w, jnp.where(x != 0, x, jnp.where(y != 0, y, z)))
    return q * jnp.where(lead < 0, -1.0, 1.0)[..., None]


def _relative(q0: Array, q1: Array) -> tuple[Array, ...]:
    """Components (c, vx, vy, vz) of q0* q1, batch axes broadcast."""
    q0, q1 = broadcast_batch((q0, 1), (q1, 1))
    w0, x0, y0, z0 = _parts(q0)
    return _hamilton(w0, -x0, -y0, -z0, *_parts(q1))


def slerp_raw(q0: Array, q1: Array, t: Array) -> Array:
    """q0 (q0* q1)^t on the shorter arc, via the half-angle ratio atan2(s, c) / s."""
    q0, q1, t = jax.lax.optimization_barrier((q0, q1, t))
    q0, q1, t = broadcast_batch((q0, 1), (q1, 1), (t, 0))
    w0, x0, y0, z0 = _parts(q0)
    n0 = jax.lax.rsqrt(w0 * w0 + x0 * x0 + y0 * y0 + z0 * z0)
    w0, x0, y0, z0 = n0 * w0, n0 * x0, n0 * y0, n0 * z0
    c, vx, vy, vz = _hamilton(w0, -x0, -y0, -z0, *_parts(q1))
    # Shorter arc: c = cos(half angle) >= 0; the sign goes into the scalar factor.
    sign = jnp.where(c < 0, -1.0, 1.0)
    s_sq = vx * vx + vy * vy + vz * vz
    th = t * atan_ratio(s_sq, jnp.abs(c))  # t theta / s, theta = atan2(s, |c|)
    ang_sq = th * th * s_sq  # (t theta)^2
    k = sign * th * sinc(ang_sq)  # sin(t theta) / s
    pw, px, py, pz = cos_from_sq(ang_sq), k * vx, k * vy, k * vz
    return _pack(*_hamilton(w0, x0, y0, z0, pw, px, py, pz))


def distance_raw(q0: Array, q1: Array) -> Array:
    """2 atan2(|v|, |c|) with (c, v) = q0* q1."""
    q0, q1 = jax.lax.optimization_barrier((q0, q1))
    c, vx, vy, vz = _relative(q0, q1)
    s_sq = vx * vx + vy * vy + vz * vz
    positive = s_sq > 0
    s = jnp.where(positive, jnp.sqrt(jnp.where(positive, s_sq, 1.0)), s_sq)
    return 2.0 * atan2(s, jnp.abs(c))


def random_raw(key: Array, shape: tuple[int, ...], dtype: DTypeLike) -> Array:
    """Shoemake's uniform unit quaternions, canonical sign not enforced."""
    u = jax.random.uniform(key, (*shape, 3), dtype=compute_dtype(dtype))
    u1, u2, u3 = u[..., 0], 2.0 * math.pi * u[..., 1], 2.0 * math.pi * u[..., 2]
    a, b = jnp.sqrt(1.0 - u1), jnp.sqrt(u1)
    return jnp.stack([a * jnp.cos(u2), a * jnp.sin(u2), b * jnp.cos(u3), b * jnp.sin(u3)], axis=-1)


# ---------------------------------------------------------------------------
# Public functions
# ---------------------------------------------------------------------------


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
