r"""Modified Rodrigues parameters (MRPs): p = n tan(theta / 4), shape (..., 3).

For the unit quaternion q = (w, v) = (cos(theta/2), sin(theta/2) n) the MRP is
p = v / (1 + w), and back q = ((1 - |p|^2), 2 p) / (1 + |p|^2). Every p in R^3 is a
rotation; q and -q give the two MRPs p and its shadow -p / |p|^2 of the same rotation.
The shadow set |p| <= 1 (w >= 0, theta in [0, pi]) is what ``from_*`` and ``compose``
return, as scipy's ``Rotation.as_mrp`` does; ``to_*`` and ``compose`` accept any p.
They are evaluated for p = u / t with t = 1 / max(1, max|p_i|) (numerator and
denominator times t^2), so a large |p| neither overflows nor loses accuracy, with no
branch on |p|.

At exactly 180 degrees |p| = 1 and both p and -p are MRPs of the rotation; the switch
between the two is a jump, and there the value and the derivatives are those of the
w >= 0 side (see each function). The rotation itself, ``to_matrix(p)``, is smooth in p
everywhere.

References:
    Shuster 1993, "A survey of attitude representations", J. Astronautical Sciences
    41(4), pp. 475-476. Schaub and Junkins, "Analytical Mechanics of Space Systems",
    Section 3.8 (the composition formula and the shadow set).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from ._coeffs import atan_ratio, cos_half, sinc_half
from ._numerics import broadcast_batch, prepare
from ._quat_raw import from_matrix_unnormalized_raw, to_matrix_raw
from ._typing import Float, Real

# ---------------------------------------------------------------------------
# Raw kernels (prepared inputs, no checks)
# ---------------------------------------------------------------------------


# A sign choice s (which of the two MRPs, or q vs -q) enters every result only through
# one scale per rotation, k, ending in a division and applied to a stacked vector by a
# broadcast. XLA then computes k once per rotation: fused into each output component
# instead, the value s is taken from could be rounded differently in each (products
# contracted into FMAs differently), mixing the two choices within one result.


def _parts(x: Array) -> list[Array]:
    return [x[..., i] for i in range(x.shape[-1])]


def _sq(x: Array, y: Array, z: Array) -> Array:
    return x * x + y * y + z * z


def _side(x: Array) -> Array:
    """-1 where x < 0, else +1 (also at +-0: the w >= 0 side owns the switch)."""
    return jnp.where(x < 0, -1.0, 1.0).astype(x.dtype)


def _homogeneous(p: Array) -> tuple[Array, Array]:
    """(t, u) with p = u / t: t = 1 / max(1, max|p_i|), u = t p (t = 1, u = p if |p_i| <= 1).

    The formulas below are homogeneous in (t, u), so they never form |p|^2 of a large p
    (no overflow, and no underflow of t^2 p) and need no branch: the scale is a
    continuous, exact function of p that drops out of the value (and, up to rounding,
    of the derivatives).
    """
    x, y, z = _parts(p)
    m = jnp.maximum(jnp.maximum(jnp.abs(x), jnp.abs(y)), jnp.maximum(jnp.abs(z), 1.0))
    t = 1.0 / m
    return t, p * t[..., None]


def _quat_parts(p: Array) -> tuple[Array, Array, Array, Array]:
    """(w, v, |q|, |v|^2) of q = (w, v) = (t^2 - |u|^2, 2 t u): the quaternion
    ((1 - |p|^2), 2 p) / (1 + |p|^2) times |q| = t^2 + |u|^2 in [1, 4]."""
    t, u = _homogeneous(p)
    tt, uu = t * t, _sq(*_parts(u))
    return tt - uu, u * (2.0 * t)[..., None], tt + uu, 4.0 * tt * uu


def shadow_raw(p: Array) -> Array:
    """-p / |p|^2 = -u / (m |u|^2) with u = p / m, m = max|p_i| (never forms |p|^2)."""
    x, y, z = _parts(p)
    m = jnp.maximum(jnp.maximum(jnp.abs(x), jnp.abs(y)), jnp.abs(z))
    u = p / m[..., None]  # p = 0: 0 / 0
    return u * (-1.0 / (m * _sq(*_parts(u))))[..., None]


def from_quat_raw(q: Array) -> Array:
    """s v / (|q| + s w), s = sign(w): the MRP of q / |q| with |p| <= 1, scale-blind.

    The denominator |q| + |w| >= |q| never cancels; s w rather than |w| keeps the
    derivative of the w >= 0 side at w = 0 (|w| would give it 0).
    """
    w, x, y, z = _parts(q)
    k = 1.0 / (_side(w) * jnp.sqrt(w * w + _sq(x, y, z)) + w)
    return q[..., 1:] * k[..., None]


def to_quat_raw(p: Array) -> Array:
    w, v, norm, _ = _quat_parts(p)
    k = _side(w) / norm  # w >= 0: for |p| > 1 this is the shadow's quaternion
    return jnp.concatenate([w[..., None], v], axis=-1) * k[..., None]


def to_matrix_from_mrp_raw(p: Array) -> Array:
    # to_matrix_raw divides by |q|^2 itself: any scale of q gives the same rotation.
    w, v, _, _ = _quat_parts(p)
    return to_matrix_raw(jnp.concatenate([w[..., None], v], axis=-1))


def from_matrix_raw(R: Array) -> Array:
    # _quat's unnormalised column (a positive or negative multiple of q): from_quat_raw
    # is blind to its scale and sign, and takes the sign of its w entry only into k.
    return from_quat_raw(from_matrix_unnormalized_raw(R))


def from_rotvec_raw(w: Array) -> Array:
    """sin(t/2) / (1 + cos(t/2)) w / t = tan(t/4) w / t, the shadow past t = pi."""
    theta_sq = _sq(*_parts(w))
    c = cos_half(theta_sq)
    k = sinc_half(theta_sq) / (_side(c) + c)
    return w * k[..., None]


def to_rotvec_raw(p: Array) -> Array:
    """2 atan2(|v|, |w|) s v / |v| of the quaternion (w, v) of p: norm in [0, pi].

    s w rather than |w|, as in ``from_quat_raw``, for the derivative at w = 0.
    """
    w, v, _, v_sq = _quat_parts(p)
    s = _side(w)
    # Divided by s = +-1 rather than multiplied: k then ends in a division, which XLA
    # computes once per rotation (see the top of this section).
    k = 2.0 * atan_ratio(v_sq, s * w) / s
    return v * k[..., None]


def compose_raw(p1: Array, p2: Array) -> Array:
    """The MRP of R(p1) R(p2) with |p| <= 1, from the MRP composition formula.

    With a = |p1|^2, b = |p2|^2: W = (1 - a)(1 - b) - 4 p1.p2,
    N = (1 - b) p1 + (1 - a) p2 + 2 p1 x p2, n = (1 + a)(1 + b), and
    p = 2 N / (s n + W), s = sign(W). Written for p_i = u_i / t_i (``_homogeneous``):
    a = |u1|^2 / t1^2 and so on, numerator and denominator times t1^2 t2^2.
    """
    # As for quaternion products: keep XLA from fusing a chain into one expression.
    p1, p2 = jax.lax.optimization_barrier((p1, p2))
    p1, p2 = broadcast_batch((p1, 1), (p2, 1))
    t1, u1 = _homogeneous(p1)
    t2, u2 = _homogeneous(p2)
    (x1, y1, z1), (x2, y2, z2) = _parts(u1), _parts(u2)
    a1, a2 = t1 * t1, t2 * t2
    b1, b2 = _sq(x1, y1, z1), _sq(x2, y2, z2)
    c1, c2 = a1 - b1, a2 - b2  # (1 - a) t1^2, (1 - b) t2^2
    tt = t1 * t2
    big_w = c1 * c2 - 4.0 * tt * (x1 * x2 + y1 * y2 + z1 * z2)
    k = 2.0 / (_side(big_w) * ((a1 + b1) * (a2 + b2)) + big_w)
    k1, k2, kx = c2 * t1, c1 * t2, 2.0 * tt
    n = jnp.stack(
        [
            k1 * x1 + k2 * x2 + kx * (y1 * z2 - z1 * y2),
            k1 * y1 + k2 * y2 + kx * (z1 * x2 - x1 * z2),
            k1 * z1 + k2 * z2 + kx * (x1 * y2 - y1 * x2),
        ],
        axis=-1,
    )
    return n * k[..., None]


# ---------------------------------------------------------------------------
# Public functions
# ---------------------------------------------------------------------------


def from_matrix(R: Real[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch 3"]:
    r"""MRP of a rotation matrix, in the shadow set |p| <= 1 (angle in [0, pi]).

    p = v / (1 + w) for the quaternion (w, v) of R with w >= 0, i.e.
    p = tan(theta / 4) n, from the same branchless matrix -> quaternion column as
    ``so3jax.quat.from_matrix`` (exact at 180 degrees, no division by a vanishing w).
    Matches scipy's ``Rotation.from_matrix(R).as_mrp()``.

    At exactly 180 degrees (|p| = 1) the result is n with the sign that makes the
    largest component of the axis positive (the first one on ties); derivatives
    there are those of the side where that MRP continues with |p| < 1.

    Args:
        R: rotation matrices, shape (..., 3, 3).

    Returns:
        MRPs, shape (..., 3), |p| <= 1.

    Examples:
        >>> print(so3.mrp.from_matrix(so3.rz(jnp.pi / 2)).round(4))  # tan(pi / 8) e_z
        [0.     0.     0.4142]
        >>> print(so3.mrp.from_matrix(jnp.diag(jnp.array([-1.0, -1.0, 1.0]))))  # pi about z
        [0. 0. 1.]
    """
    (R,), dtype = prepare("mrp.from_matrix", ("R", R, (3, 3)))
    return from_matrix_raw(R).astype(dtype)


def to_matrix(p: Real[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    r"""Rotation matrix of an MRP; any p in R^3 (|p| > 1 is the shadow of a |p| <= 1 one).

    R = I + (8 [p]x^2 + 4 (1 - |p|^2) [p]x) / (1 + |p|^2)^2, evaluated as the
    rotation of the quaternion ((1 - |p|^2), 2 p), scaled by t^2 = 1 / max(1, |p_i|)^2
    so that a large |p| neither overflows nor loses accuracy. No branch: smooth in p
    everywhere, with the derivatives of the closed form. (The literature's attitude
    matrix, a passive rotation, is its transpose: the sign of the [p]x term flips.)

    Args:
        p: MRPs, shape (..., 3).

    Returns:
        Rotation matrices, shape (..., 3, 3).

    Examples:
        >>> print(so3.mrp.to_matrix(jnp.array([0.0, 0.0, 1.0])).round(4))  # pi about z
        [[-1.  0.  0.]
         [ 0. -1.  0.]
         [ 0.  0.  1.]]
        >>> print(so3.mrp.to_matrix(jnp.array([0.0, 0.0, 1e30])).round(4))  # 2 pi: identity
        [[1. 0. 0.]
         [0. 1. 0.]
         [0. 0. 1.]]
    """
    (p,), dtype = prepare("mrp.to_matrix", ("p", p, (3,)))
    return to_matrix_from_mrp_raw(p).astype(dtype)


def from_quat(q: Real[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 3"]:
    r"""MRP of a quaternion (w, x, y, z), in the shadow set |p| <= 1.

    p = s v / (|q| + s w) with s = -1 for w < 0, else +1: v / (1 + w) for the unit
    quaternion of the pair q, -q with w >= 0, blind to the scale of q (a zero q gives
    NaN). Matches scipy's ``as_mrp``. At w = 0 (180 degrees) the result is v / |v|,
    the sign of the given q, and the derivatives are those of the w >= 0 side.

    Args:
        q: non-zero quaternions (w, x, y, z), shape (..., 4).

    Returns:
        MRPs, shape (..., 3), |p| <= 1.

    Examples:
        >>> print(so3.mrp.from_quat(jnp.array([-0.6, 0.0, 0.8, 0.0])))  # w < 0: uses -q
        [ 0.  -0.5  0. ]
    """
    (q,), dtype = prepare("mrp.from_quat", ("q", q, (4,)))
    return from_quat_raw(q).astype(dtype)


def to_quat(p: Real[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 4"]:
    r"""Unit quaternion (w, x, y, z) of an MRP, with w >= 0.

    q = ((1 - |p|^2), 2 p) / (1 + |p|^2) for |p| <= 1; for |p| > 1 (where that w is
    negative) its negative, the quaternion of the shadow -p / |p|^2, so w >= 0 always.
    Overflow-safe for large |p| (scaled as in ``to_matrix``). At |p| = 1
    (180 degrees) q = (0, p); the jump to (0, -p) just past it is the choice w >= 0,
    and the derivatives at |p| = 1 are those of |p| <= 1.

    Args:
        p: MRPs, shape (..., 3).

    Returns:
        Unit quaternions (w, x, y, z) with w >= 0, shape (..., 4).

    Examples:
        >>> print(so3.mrp.to_quat(jnp.array([0.5, 0.0, 0.0])))
        [0.6 0.8 0.  0. ]
        >>> print(so3.mrp.to_quat(jnp.array([2.0, 0.0, 0.0])))  # the shadow (-0.5, 0, 0)
        [ 0.6 -0.8  0.   0. ]
    """
    (p,), dtype = prepare("mrp.to_quat", ("p", p, (3,)))
    return to_quat_raw(p).astype(dtype)


def from_rotvec(w: Real[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
    r"""MRP of a rotation vector: tan(t / 4) w / t, t = |w|, mapped to |p| <= 1.

    Computed as sin(t/2) / (1 + cos(t/2)) w / t with the polynomial half-angle sine
    and cosine (smooth at w = 0); past t = pi (cos(t/2) < 0) the shadow
    -sin(t/2) / (1 - cos(t/2)) w / t is taken, so any w works. Matches scipy's
    ``Rotation.from_rotvec(w).as_mrp()``. At t = pi exactly both w / t and -w / t
    are MRPs of the rotation; which one follows the rounding of cos(t/2).

    Args:
        w: rotation vectors, radians, shape (..., 3).

    Returns:
        MRPs, shape (..., 3), |p| <= 1.

    Examples:
        >>> print(so3.mrp.from_rotvec(jnp.array([0.0, jnp.pi / 2, 0.0])).round(4))
        [0.     0.4142 0.    ]
        >>> print(so3.mrp.from_rotvec(jnp.array([0.0, 3 * jnp.pi / 2, 0.0])).round(4))
        [ 0.     -0.4142  0.    ]
    """
    (w,), dtype = prepare("mrp.from_rotvec", ("w", w, (3,)))
    return from_rotvec_raw(w).astype(dtype)


def to_rotvec(p: Real[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
    r"""Rotation vector of an MRP, with norm in [0, pi]: 4 atan(|p|) p / |p| for |p| <= 1.

    Computed as 2 atan2(|v|, |w|) sign(w) v / |v| of the quaternion
    (w, v) = ((1 - |p|^2), 2 p) (scaled as in ``to_matrix``), which for |p| > 1 is the
    rotation vector of the shadow, -4 atan(1 / |p|) p / |p|. The arctangent ratio is a
    polynomial near p = 0 (no division by |p|). At |p| = 1 the result is pi p, with
    the derivatives of |p| <= 1.

    Args:
        p: MRPs, shape (..., 3).

    Returns:
        Rotation vectors, shape (..., 3).

    Examples:
        >>> print(so3.mrp.to_rotvec(jnp.array([0.0, 0.0, 1.0])).round(4))
        [0.     0.     3.1416]
    """
    (p,), dtype = prepare("mrp.to_rotvec", ("p", p, (3,)))
    return to_rotvec_raw(p).astype(dtype)


def compose(
    p1: Real[ArrayLike, "*#batch 3"], p2: Real[ArrayLike, "*#batch 3"]
) -> Float[Array, "*batch 3"]:
    r"""MRP of R(p1) R(p2) (apply p2 first, as ``so3jax.compose``), with |p| <= 1.

    The MRP composition formula, without quaternions: with a = |p1|^2, b = |p2|^2,

        p = ((1 - b) p1 + (1 - a) p2 + 2 p1 x p2) / (1 + a b - 2 p1.p2),

    or, when the result would leave the shadow set ((1 - a)(1 - b) < 4 p1.p2, a
    rotation past 180 degrees), its shadow, the same numerator over -|p1 + p2|^2.
    The denominator chosen is the larger of the two, so it never vanishes (no
    singularity at 360 degrees). Inputs of any norm work (scaled as in ``to_matrix``).
    At exactly 180 degrees (the two denominators equal) the first form is used,
    value and derivatives alike.

    Args:
        p1, p2: MRPs, shapes (..., 3) that broadcast.

    Returns:
        MRPs, shape (broadcast(...), 3), |p| <= 1.

    References:
        Schaub and Junkins, "Analytical Mechanics of Space Systems", Section 3.8 (MRP
        addition), written here for the active product R(p1) R(p2).

    Examples:
        >>> p = so3.mrp.from_rotvec(jnp.array([0.0, 0.0, 1.0]))
        >>> print(so3.mrp.to_rotvec(so3.mrp.compose(p, p)).round(4))
        [0. 0. 2.]
        >>> q = so3.mrp.from_rotvec(jnp.array([0.0, 0.0, 2.0]))
        >>> print(so3.mrp.to_rotvec(so3.mrp.compose(q, q)).round(4))  # 4 rad = -(2 pi - 4)
        [ 0.      0.     -2.2832]
    """
    (p1, p2), dtype = prepare("mrp.compose", ("p1", p1, (3,)), ("p2", p2, (3,)))
    return compose_raw(p1, p2).astype(dtype)


def inverse(p: Real[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
    r"""MRP of the inverse rotation, -p: R(-p) = R(p)^T, and |-p| = |p|.

    Args:
        p: MRPs, shape (..., 3).

    Returns:
        -p, shape (..., 3).

    Examples:
        >>> p = jnp.array([0.1, -0.2, 0.3])
        >>> print(so3.mrp.compose(p, so3.mrp.inverse(p)).round(4))
        [0. 0. 0.]
    """
    (p,), dtype = prepare("mrp.inverse", ("p", p, (3,)))
    return (-p).astype(dtype)


def shadow(p: Real[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
    r"""The shadow MRP -p / |p|^2: the other MRP of the same rotation.

    It swaps the sets |p| < 1 and |p| > 1, and maps |p| = 1 to -p; shadow(shadow(p)) = p.
    Formed from p / max|p_i| (no overflow or underflow of |p|^2). p = 0, the
    identity, whose shadow lies at infinity, gives non-finite values.

    Args:
        p: non-zero MRPs, shape (..., 3).

    Returns:
        -p / |p|^2, shape (..., 3).

    Examples:
        >>> print(so3.mrp.shadow(jnp.array([0.0, 0.5, 0.0])))
        [-0. -2. -0.]
    """
    (p,), dtype = prepare("mrp.shadow", ("p", p, (3,)))
    return shadow_raw(p).astype(dtype)
