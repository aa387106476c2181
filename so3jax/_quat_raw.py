"""Quaternion kernels on prepared arrays (no checks, no casts), shared with the matrix code.

Scalar first, q = (w, x, y, z). The public functions in ``_quat`` and ``_quat_convert``
check and cast, then call these.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import DTypeLike

from ._coeffs import atan_ratio, cos_from_sq, cos_half, sinc, sinc_half
from ._numerics import broadcast_batch, compute_dtype, safe_sqrt
from ._trig import atan2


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


# (sign, component of p, component of q) of each term of each component of pq.
_HAMILTON_TERMS = (
    ((1, 0, 0), (-1, 1, 1), (-1, 2, 2), (-1, 3, 3)),
    ((1, 0, 1), (1, 1, 0), (1, 2, 3), (-1, 3, 2)),
    ((1, 0, 2), (-1, 1, 3), (1, 2, 0), (1, 3, 1)),
    ((1, 0, 3), (1, 1, 2), (-1, 2, 1), (1, 3, 0)),
)


def hamilton(p: Sequence, q: Sequence) -> tuple:
    """The components of the Hamilton product pq from the four components of p and q.

    Components are arrays of one batch shape (JAX or numpy) or None for an exact zero,
    whose terms are skipped (an elementary rotation's quaternion has two); a component
    of pq with no term left is None.
    """
    out = []
    for row in _HAMILTON_TERMS:
        total = None
        for sign, i, j in row:
            if p[i] is None or q[j] is None:
                continue
            term = p[i] * q[j]
            if total is None:
                total = term if sign > 0 else -term
            else:
                total = total + term if sign > 0 else total - term
        out.append(total)
    return tuple(out)


def multiply_raw(p: Array, q: Array) -> Array:
    """Hamilton product pq = (p0 q0 - p.q, p0 q + q0 p + p x q), broadcast batch axes."""
    # The barrier keeps a chain of products from being fused into one 4^n expression.
    p, q = jax.lax.optimization_barrier((p, q))
    p, q = broadcast_batch((p, 1), (q, 1))
    return _pack(*hamilton(_parts(p), _parts(q)))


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
    choice = largest((t0, t1, t2, t3))  # the largest pivot
    return columns, choice


def largest(keys: Sequence[Array]) -> tuple[Array, Array, Array]:
    """Which of four keys is largest, as three comparisons for ``pick``.

    Elementwise (argmax over a stacked axis would split XLA's fused loop); ties go to
    the first.
    """
    k0, k1, k2, k3 = keys
    return k0 >= k1, k2 >= k3, jnp.maximum(k0, k1) >= jnp.maximum(k2, k3)


def pick(choice: Sequence[Array], c0, c1, c2, c3):
    """The candidate that ``largest`` chose."""
    first, second, pair = choice
    return jnp.where(pair, jnp.where(first, c0, c1), jnp.where(second, c2, c3))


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
    cand = pick(tuple(b[..., None] for b in choice), *(_pack(*col) for col in columns))
    norm_sq = pick(choice, *(sum(e * e for e in col) for col in columns))
    sign = jnp.where(pick(choice, *(col[0] for col in columns)) < 0, -1.0, 1.0)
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
        jnp.where(proper, pick(choice, *(col[i] for col in columns)), jnp.nan) for i in range(4)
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
    return hamilton((w0, -x0, -y0, -z0), _parts(q1))


def slerp_raw(q0: Array, q1: Array, t: Array) -> Array:
    """q0 (q0* q1)^t on the shorter arc, via the half-angle ratio atan2(s, c) / s."""
    q0, q1, t = jax.lax.optimization_barrier((q0, q1, t))
    q0, q1, t = broadcast_batch((q0, 1), (q1, 1), (t, 0))
    w0, x0, y0, z0 = _parts(q0)
    n0 = jax.lax.rsqrt(w0 * w0 + x0 * x0 + y0 * y0 + z0 * z0)
    w0, x0, y0, z0 = n0 * w0, n0 * x0, n0 * y0, n0 * z0
    c, vx, vy, vz = hamilton((w0, -x0, -y0, -z0), _parts(q1))
    # Shorter arc: c = cos(half angle) >= 0; the sign goes into the scalar factor.
    sign = jnp.where(c < 0, -1.0, 1.0)
    s_sq = vx * vx + vy * vy + vz * vz
    th = t * atan_ratio(s_sq, jnp.abs(c))  # t theta / s, theta = atan2(s, |c|)
    ang_sq = th * th * s_sq  # (t theta)^2
    k = sign * th * sinc(ang_sq)  # sin(t theta) / s
    pw, px, py, pz = cos_from_sq(ang_sq), k * vx, k * vy, k * vz
    return _pack(*hamilton((w0, x0, y0, z0), (pw, px, py, pz)))


def distance_raw(q0: Array, q1: Array) -> Array:
    """2 atan2(|v|, |c|) with (c, v) = q0* q1."""
    q0, q1 = jax.lax.optimization_barrier((q0, q1))
    c, vx, vy, vz = _relative(q0, q1)
    s_sq = vx * vx + vy * vy + vz * vz
    return 2.0 * atan2(safe_sqrt(s_sq), jnp.abs(c))


def random_raw(key: Array, shape: tuple[int, ...], dtype: DTypeLike) -> Array:
    """Shoemake's uniform unit quaternions, canonical sign not enforced."""
    u = jax.random.uniform(key, (*shape, 3), dtype=compute_dtype(dtype))
    u1, u2, u3 = u[..., 0], 2.0 * math.pi * u[..., 1], 2.0 * math.pi * u[..., 2]
    a, b = jnp.sqrt(1.0 - u1), jnp.sqrt(u1)
    return jnp.stack([a * jnp.cos(u2), a * jnp.sin(u2), b * jnp.cos(u3), b * jnp.sin(u3)], axis=-1)
