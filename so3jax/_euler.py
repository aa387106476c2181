r"""Euler angles in all 24 conventions: 12 axis sequences, intrinsic or extrinsic.

``seq`` is three letters from xyz as in scipy: uppercase = intrinsic (rotations about
the axes of the moving frame), lowercase = extrinsic (about the fixed axes). With the
counter-clockwise elementary rotations ``rx``, ``ry``, ``rz``:

    intrinsic "ABC":  R = R_A(a0) R_B(a1) R_C(a2)
    extrinsic "abc":  R = R_c(a2) R_b(a1) R_a(a0)

so intrinsic "ABC" equals extrinsic "cba" with the angles reversed. Yaw, pitch, roll
as in the "3D Rotations" lecture, R = Ry(yaw) Rx(pitch) Rz(roll), is intrinsic "YXZ".

Matrix -> angles goes through the unit quaternion (branchless Shepperd/Markley) and the
quaternion method of Bernardes & Viollet, the one scipy uses: one generic algorithm for
all sequences, ``atan2`` only, with the half-sum and half-difference of the outer
angles taken from well-conditioned pairs of quaternion entries.
"""

from __future__ import annotations

import functools
import math
from typing import cast

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from ._numerics import (
    check_shape,
    compute_dtype,
    default_atol,
    eps,
    float_dtype,
    prepare,
    safe_sqrt,
)
from ._quat_raw import from_matrix_unnormalized_raw as quat_from_matrix_raw
from ._quat_raw import hamilton
from ._quat_raw import to_matrix_raw as quat_to_matrix_raw
from ._trig import atan2, sinc_cos
from ._typing import Bool, Float, Real

_PROPER = ("zxz", "xyx", "yzy", "zyz", "xzx", "yxy")
_TAIT_BRYAN = ("xyz", "yzx", "zxy", "xzy", "zyx", "yxz")
VALID_SEQS = tuple(s.upper() for s in _PROPER + _TAIT_BRYAN) + _PROPER + _TAIT_BRYAN

# Below this relative size of the vanishing pair of quaternion entries the middle angle
# is at its singular value to rounding and the locked convention is used. Its effect on
# the rebuilt rotation is of the same order (a few ulp).
_LOCK_RTOL_ULPS = 2.0


def _is_short_seq(seq: object) -> bool:
    """One or two letters from xyz, all upper or all lower case, consecutive ones different."""
    return (
        isinstance(seq, str)
        and 1 <= len(seq) <= 2
        and (set(seq) <= set("xyz") or set(seq) <= set("XYZ"))
        and all(a != b for a, b in zip(seq[:-1], seq[1:], strict=True))
    )


def parse_seq(fn: str, seq: str) -> tuple[tuple[int, int, int], bool]:
    """Axis indices (x=0, y=1, z=2) and ``extrinsic`` of a sequence, checked at trace time."""
    if not isinstance(seq, str) or seq not in VALID_SEQS:
        # A general rotation needs three angles; scipy's as_euler also takes three letters only.
        short = " (one- and two-axis sequences only for to_matrix)" if _is_short_seq(seq) else ""
        raise ValueError(
            f"so3jax.{fn}: seq must be a string of three letters{short}, "
            f"one of {', '.join(VALID_SEQS)} "
            f"(uppercase intrinsic, lowercase extrinsic), got {seq!r}"
        )
    axes = cast("tuple[int, int, int]", tuple("xyz".index(ch) for ch in seq.lower()))
    return axes, seq.islower()


def _parse_any_seq(fn: str, seq: str) -> tuple[tuple[int, ...], bool]:
    """As ``parse_seq``, also accepting the one- and two-axis sequences of ``to_matrix``."""
    if _is_short_seq(seq):
        return tuple("xyz".index(ch) for ch in seq.lower()), seq.islower()
    if not isinstance(seq, str) or seq not in VALID_SEQS:
        raise ValueError(
            f"so3jax.{fn}: seq must be a string of 1 to 3 letters from xyz, all uppercase "
            "(intrinsic) or all lowercase (extrinsic), no two consecutive equal: "
            "X, Y, Z, XY, XZ, YX, YZ, ZX, ZY, their lowercase, "
            f"or one of {', '.join(VALID_SEQS)}; got {seq!r}"
        )
    return parse_seq(fn, seq)


def to_matrix_raw(angles: Array, axes: tuple[int, ...], extrinsic: bool) -> Array:
    """The product of the (one to three) elementary rotations, through their quaternions.

    Half angles: (cos(a/2), sin(a/2) e_axis) from the polynomial ``sinc_cos`` (no call
    of XLA's sin or cos), multiplied with the zero components skipped, then one
    quaternion -> matrix.
    """
    factors = []
    for n, ax in enumerate(axes):
        half = 0.5 * angles[..., n]
        s, c = sinc_cos(half * half)
        q: list = [c, None, None, None]
        q[1 + ax] = half * s
        factors.append(q)
    if extrinsic:
        factors = factors[::-1]
    product = functools.reduce(hamilton, factors)
    zero = jnp.zeros_like(angles[..., 0])
    return quat_to_matrix_raw(jnp.stack([zero if c is None else c for c in product], axis=-1))


def _permuted_quaternion(q: Array, axes: tuple[int, int, int], extrinsic: bool):
    """Bernardes & Viollet's (a, b, c, d) of a unit quaternion q = (w, x, y, z).

    For the extrinsic order (i, j, k), the middle angle is 2 atan2(|(c, d)|, |(a, b)|)
    (minus pi/2 for Tait-Bryan), the half-sum of the outer angles atan2(b, a) and the
    half-difference atan2(d, c).
    """
    i, j, k = axes if extrinsic else axes[::-1]
    proper = i == k
    if proper:
        k = 3 - i - j
    sign = (i - j) * (j - k) * (k - i) // 2  # parity of the permutation (i, j, k)
    w, v = q[..., 0], q[..., 1:]
    if proper:
        a, b, c, d = w, v[..., i], v[..., j], sign * v[..., k]
    else:
        a = w - v[..., j]
        b = v[..., i] + sign * v[..., k]
        c = v[..., j] + w
        d = sign * v[..., k] - v[..., i]
    return a, b, c, d, proper, sign


def _atan2_pi(y: Array, x: Array) -> Array:
    """atan2 with the range (-pi, pi]: atan2(-0.0, x < 0) = -pi is moved to pi."""
    angle = atan2(y, x)
    return jnp.where(angle <= -math.pi, angle + 2.0 * math.pi, angle)


def from_matrix_raw(R: Array, axes: tuple[int, int, int], extrinsic: bool) -> Array:
    q = quat_from_matrix_raw(R)
    a, b, c, d, proper, sign = _permuted_quaternion(q, axes, extrinsic)
    ab_sq, cd_sq = a * a + b * b, c * c + d * d
    rtol_sq = (_LOCK_RTOL_ULPS * eps(q)) ** 2
    total = ab_sq + cd_sq
    # Written so that NaN compares False and falls through to the generic formula.
    lock_zero = cd_sq <= rtol_sq * total  # raw middle angle 0: only the sum is defined
    lock_pi = ab_sq <= rtol_sq * total  # raw middle angle pi: only the difference
    locked = lock_zero | lock_pi

    # With h_s = atan2(b, a), h_d = atan2(d, c), the outer angles h_s -+ h_d are the
    # arguments of (a + ib)(c -+ id): one atan2 each, already in (-pi, pi], so no
    # rounding from adding or wrapping 2 pi. At lock these products vanish and the
    # first angle is the argument of (a + ib)^2 (2 h_s) or (c + id)^2 (2 h_d).
    diff_y, diff_x = b * c - a * d, a * c + b * d  # h_s - h_d
    sum_y, sum_x = b * c + a * d, a * c - b * d  # h_s + h_d
    locked_y = jnp.where(lock_zero, 2.0 * a * b, (-2.0 if extrinsic else 2.0) * c * d)
    locked_x = jnp.where(lock_zero, a * a - b * b, c * c - d * d)
    if extrinsic:
        first_y, first_x = diff_y, diff_x
        third_y, third_x = sum_y, sum_x
    else:
        first_y, first_x = sum_y, sum_x
        third_y, third_x = diff_y, diff_x
    # Double where: the atan2 whose generic arguments vanish sees a finite pair instead.
    first_y = jnp.where(locked, locked_y, first_y)
    first_x = jnp.where(locked, locked_x, first_x)
    third_y = jnp.where(locked, 0.0, third_y)
    third_x = jnp.where(locked, 1.0, third_x)
    if not proper:
        # The Tait-Bryan angle sign(i, j, k) (h_s + h_d) of Bernardes & Viollet.
        if extrinsic:
            third_y = sign * third_y
        else:
            first_y = sign * first_y

    ab, cd = safe_sqrt(ab_sq), safe_sqrt(cd_sq)
    if proper:
        middle = 2.0 * atan2(cd, ab)
    else:
        # 2 atan2(|cd|, |ab|) - pi/2, written without the constant pi/2.
        middle = 2.0 * atan2(cd - ab, cd + ab)
    return jnp.stack([_atan2_pi(first_y, first_x), middle, _atan2_pi(third_y, third_x)], axis=-1)


def lock_distance_raw(R: Array, axes: tuple[int, int, int], extrinsic: bool) -> Array:
    """Distance of the middle angle from its nearest singular value, radians."""
    q = quat_from_matrix_raw(R)
    a, b, c, d, _, _ = _permuted_quaternion(q, axes, extrinsic)
    ab_sq, cd_sq = a * a + b * b, c * c + d * d
    return 2.0 * atan2(jnp.sqrt(jnp.minimum(ab_sq, cd_sq)), jnp.sqrt(jnp.maximum(ab_sq, cd_sq)))


# ---------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------


def to_matrix(angles: Real[ArrayLike, "*batch 3"], seq: str) -> Float[Array, "*batch 3 3"]:
    r"""Rotation matrix of Euler angles.

    Intrinsic "ABC": R = R_A(a0) R_B(a1) R_C(a2); extrinsic "abc": R = R_c(a2) R_b(a1)
    R_a(a0), with the counter-clockwise elementary rotations ``rx``, ``ry``, ``rz``.
    One or two axes as in scipy's ``from_euler``: "AB" gives R_A(a0) R_B(a1), "ab"
    gives R_b(a1) R_a(a0), "a" or "A" gives R_a(a0).
    Example: yaw, pitch, roll as in the "3D Rotations" lecture,
    R = Ry(yaw) Rx(pitch) Rz(roll), is ``to_matrix(jnp.stack([yaw, pitch, roll], -1), "YXZ")``;
    at pitch = pi/2 only yaw - roll is determined (gimbal lock, see ``from_matrix``).

    Args:
        angles: Euler angles in radians, shape (..., len(seq)), in the order of ``seq``.
            The last axis is the angle axis also for one axis: shape (..., 1) (scipy
            also takes shape (N,) there, so3jax does not).
        seq: one to three letters from xyz, no two consecutive equal; uppercase
            intrinsic, lowercase extrinsic (as in scipy). A Python string, checked at
            trace time (static under jit: ``jax.jit(f, static_argnames="seq")`` or a
            closure).

    Returns:
        Rotation matrices, shape (..., 3, 3).

    Examples:
        >>> R = so3.euler.to_matrix(jnp.array([0.0, 0.0, jnp.pi / 2]), "xyz")
        >>> print(bool(jnp.allclose(R, so3.rz(jnp.pi / 2), atol=1e-6)))
        True
        >>> yaw, pitch, roll = 0.3, 0.2, 0.1
        >>> R = so3.euler.to_matrix(jnp.array([yaw, pitch, roll]), "YXZ")
        >>> print(bool(jnp.allclose(R, so3.ry(yaw) @ so3.rx(pitch) @ so3.rz(roll), atol=1e-6)))
        True
        >>> R = so3.euler.to_matrix(jnp.array([0.3, 0.2]), "ZY")  # two axes
        >>> print(bool(jnp.allclose(R, so3.rz(0.3) @ so3.ry(0.2), atol=1e-6)))
        True
    """
    axes, extrinsic = _parse_any_seq("euler.to_matrix", seq)
    if len(axes) == 3:
        (angles,), dtype = prepare("euler.to_matrix", ("angles", angles, (3,)))
        return to_matrix_raw(angles, axes, extrinsic).astype(dtype)
    n = len(axes)
    shape = jnp.shape(angles)
    if not shape or shape[-1] != n:
        # Name the seq: the number of angles and of letters disagree, either may be wrong.
        raise ValueError(
            f"so3jax.euler.to_matrix: expected angles of shape (..., {n}) for seq {seq!r} "
            f"(one angle per letter), got shape {tuple(shape)}; three angles take a "
            f"three-letter seq, one of {', '.join(VALID_SEQS)}"
        )
    (angles,), dtype = prepare("euler.to_matrix", ("angles", angles, (n,)))
    return to_matrix_raw(angles, axes, extrinsic).astype(dtype)


def from_matrix(R: Real[ArrayLike, "*batch 3 3"], seq: str) -> Float[Array, "*batch 3"]:
    r"""Euler angles of a rotation matrix, the inverse of ``to_matrix``.

    Via the unit quaternion q = (w, x, y, z) of R: for the extrinsic axis order
    (i, j, k) (the intrinsic one reversed) Bernardes & Viollet permute q into (a, b, c,
    d), e.g. (w, q_i, q_j, +-q_k) for proper Euler angles; then
    a1 = 2 atan2(|(c, d)|, |(a, b)|) (minus pi/2 for Tait-Bryan), and the outer angles
    are atan2(b, a) -+ atan2(d, c), each computed as one atan2, the argument of
    (a + ib)(c -+ id). Only ``atan2``: accurate up to the singularity, where the outer
    angles individually lose accuracy as eps / distance (the problem's conditioning)
    but the rebuilt rotation stays accurate to a few ulp.

    Ranges (scipy's): a0, a2 in (-pi, pi]; a1 in [-pi/2, pi/2] for Tait-Bryan, [0, pi]
    for proper Euler angles.

    Gimbal lock (a1 at +-pi/2 for Tait-Bryan, at 0 or pi for proper Euler angles, to
    rounding: |(c, d)| or |(a, b)| below 2 eps |q|, a1 within about 4 eps rad): only
    a0 + a2 or a0 - a2 is determined. Then a2 = 0 and a0 carries
    the determined combination, as in scipy (which also warns; nothing warns here, see
    ``is_gimbal_locked``). Values and gradients are finite there: the undetermined
    ``atan2`` is evaluated on safe inputs (double where), and the derivative of a1 at
    its singular value is taken as 0 (a1 has a corner there).

    Args:
        R: rotation matrices, shape (..., 3, 3).
        seq: as in ``to_matrix``; checked at trace time.

    Returns:
        Euler angles in radians, shape (..., 3).

    References:
        Bernardes & Viollet 2022, "Quaternion to Euler angles conversion: A direct,
        general and computationally efficient method", PLoS ONE 17(11): e0276302;
        Shuster & Markley 2006, "General formula for extracting the Euler angles",
        J. Guidance, Control, and Dynamics 29(1).

    Examples:
        >>> R = so3.rz(0.3) @ so3.ry(0.2) @ so3.rx(0.1)
        >>> print(so3.euler.from_matrix(R, "xyz").round(4))  # extrinsic: x first
        [0.1 0.2 0.3]
        >>> print(so3.euler.from_matrix(R, "ZYX").round(4))  # the same R, intrinsic
        [0.3 0.2 0.1]
    """
    axes, extrinsic = parse_seq("euler.from_matrix", seq)
    (R,), dtype = prepare("euler.from_matrix", ("R", R, (3, 3)))
    return from_matrix_raw(R, axes, extrinsic).astype(dtype)


def is_gimbal_locked(
    R: Real[ArrayLike, "*batch 3 3"], seq: str, atol: float | None = None
) -> Bool[Array, "*batch"]:
    r"""Whether the middle Euler angle of R is within ``atol`` of its singular value.

    The singular values are +-pi/2 (Tait-Bryan) and 0, pi (proper Euler). The distance
    is 2 atan2(min(|(a, b)|, |(c, d)|), max(...)) in the notation of ``from_matrix``,
    accurate to rounding. Near the singularity the first and third angles are
    individually determined only to about eps / distance. Traceable (a boolean array,
    usable under jit with ``jnp.where``); NaN gives False.

    Args:
        R: rotation matrices, shape (..., 3, 3).
        seq: as in ``to_matrix``; checked at trace time.
        atol: tolerance in radians; default sqrt(eps) of the dtype (3.5e-4 float32,
            1.5e-8 float64).

    Returns:
        Booleans, shape (...).

    Examples:
        >>> R = so3.euler.to_matrix(jnp.array([0.3, jnp.pi / 2, 0.1]), "xyz")
        >>> print(so3.euler.is_gimbal_locked(R, "xyz"), so3.euler.is_gimbal_locked(R, "zxz"))
        True False
    """
    axes, extrinsic = parse_seq("euler.is_gimbal_locked", seq)
    R = jnp.asarray(R)
    check_shape("euler.is_gimbal_locked", "R", R, (3, 3))
    dtype = float_dtype(R)
    R = R.astype(compute_dtype(dtype))
    tol = default_atol(dtype) if atol is None else atol
    return lock_distance_raw(R, axes, extrinsic) <= tol
