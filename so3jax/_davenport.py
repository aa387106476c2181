r"""Davenport angles: rotations about three axes n1, n2, n3 with n2 orthogonal to n1 and n3.

``axes`` holds the axes as rows; they are normalised. With R_n(t) the counter-clockwise
rotation by t about the unit vector n:

    extrinsic:  R = R_n3(a2) R_n2(a1) R_n1(a0)
    intrinsic:  R = R_n1(a0) R_n2(a1) R_n3(a2)

n1 and n3 need not be orthogonal (Shuster & Markley 2003); n3 = n1 or n3 = -n1 is allowed.
The 24 Euler conventions are the coordinate-axis cases: extrinsic with rows e_x, e_y, e_z
is the sequence "xyz", intrinsic with the same rows "XYZ".

Matrix -> angles is scipy's reduction to proper Euler angles. For the extrinsic order (the
intrinsic one reverses the axes) n3 = R_n2(-lam) n1 with lam = atan2(n3.(n1 x n2), n1.n3),
so R_n3(t) = R_n2(-lam) R_n1(t) R_n2(lam) and R_n2(lam) R = R_n1(a2) R_n2(a1 + lam) R_n1(a0):
Euler angles about (n1, n2, n1), which in the frame (n1, n2, n1 x n2) are those of "xyx".
Its quaternion is q_lam q with q_lam = (cos(lam/2), sin(lam/2) n2), read in that frame, and
the Euler angles follow by the method of Bernardes & Viollet as in ``so3jax.euler``. For
lam < 0 the axis n2 is negated first (then lam >= 0) and so is a1 at the end, as in scipy,
which keeps a1 of the Tait-Bryan sequences in [-pi/2, pi/2].

Concrete axes are turned into Python floats at trace time and products with their exact
zeros are skipped: for the coordinate axes the kernels shrink to about those of
``so3jax.euler``, and an exactly locked matrix is detected as such.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from ._euler import _LOCK_RTOL_ULPS, _atan2_pi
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

_ORDERS = {"extrinsic": True, "e": True, "intrinsic": False, "i": False}
# scipy's bound on the dot products of the normalised consecutive axes (float64 axes);
# axes given in a lower precision get 4 ulp of theirs.
_ORTHOGONAL_ATOL = 1e-7
# n3.(n1 x n2) within this many ulp of 0 is 0: n3 = n1 given twice gives lam = 0 exactly
# (a1 in [0, pi]) instead of a range chosen by the sign of a rounding error.
_SNAP_ULPS = 8.0

# The rows n1, n2, n3: an array or nested sequences of floats, as in scipy.
AxesLike = ArrayLike | Sequence[Sequence[float | int]]  # int spelled out for beartype
# A scalar of the axes' geometry: a Python float for concrete axes, else a traced 0-d array.
Scalar = float | Array


def _parse_order(fn: str, order: str) -> bool:
    if not isinstance(order, str) or order not in _ORDERS:
        raise ValueError(
            f"so3jax.{fn}: order must be 'extrinsic' or 'intrinsic' ('e' or 'i'), got {order!r}"
        )
    return _ORDERS[order]


def _unit_axes(fn: str, axes: AxesLike) -> tuple[np.ndarray | Array, bool]:
    """The normalised rows and whether they are concrete (checked) or traced (not checked)."""
    shape = tuple(np.shape(axes))
    if shape != (3, 3):
        raise ValueError(
            f"so3jax.{fn}: expected axes of shape (3, 3) (rows n1, n2, n3), got shape {shape}"
        )
    try:
        raw = np.asarray(axes)
    except jax.errors.TracerArrayConversionError:
        return jnp.asarray(axes), False
    given = raw.dtype if jnp.issubdtype(raw.dtype, jnp.floating) else np.dtype(np.float64)
    tol = max(_ORTHOGONAL_ATOL, 4.0 * float(jnp.finfo(given).eps))
    n = raw.astype(np.float64)
    norms = np.sqrt(np.sum(n * n, axis=-1))
    for k in range(3):
        if norms[k] == 0.0:
            raise ValueError(f"so3jax.{fn}: axes[{k}] is zero, got axes {n.tolist()}")
    n = n / norms[:, None]
    dots = (float(n[0] @ n[1]), float(n[1] @ n[2]))
    if abs(dots[0]) > tol or abs(dots[1]) > tol:  # NaN axes pass and give NaN
        raise ValueError(
            f"so3jax.{fn}: axes[1] must be orthogonal to axes[0] and axes[2] (normalised "
            f"|dot| <= {tol:.3g}), got dot products {dots[0]:.3g} and {dots[1]:.3g}"
        )
    return n, True


def _rows(n: np.ndarray | Array, concrete: bool) -> list[list[Scalar]]:
    if concrete:
        return [[float(x) for x in row] for row in np.asarray(n)]
    return [[n[i, j] for j in range(3)] for i in range(3)]


def _geometry(fn: str, axes: AxesLike, dtype) -> tuple[np.ndarray | Array, bool]:
    """Normalised axes: float64 numpy when concrete, traced arrays of ``dtype`` otherwise."""
    n, concrete = _unit_axes(fn, axes)
    if not concrete:
        n = jnp.asarray(n).astype(dtype)
        n = n / jnp.sqrt(jnp.sum(n * n, axis=-1, keepdims=True))
    return n, concrete


def _frame(n, concrete: bool, extrinsic: bool):
    """Rows n1, n2, n1 x n2 of the frame, (cos, sin)(lam / 2) times a positive factor, flip.

    The half angle is (1 + cos lam, sin lam) or (sin lam, 1 - cos lam), whichever is
    well conditioned: exact for lam in {0, pi/2, pi}, so the coordinate axes give
    exactly the quaternion entries of ``so3jax.euler`` (up to a factor 2).
    """
    xp = np if concrete else jnp
    n1, n2, n3 = (n[0], n[1], n[2]) if extrinsic else (n[2], n[1], n[0])
    tiny = _SNAP_ULPS * float(jnp.finfo(n.dtype).eps)
    cos_lam = xp.sum(n1 * n3)
    sin_lam = xp.sum(n3 * xp.cross(n1, n2))
    sin_lam = xp.where(xp.abs(sin_lam) <= tiny, 0.0, sin_lam)
    flip = sin_lam < 0
    n2 = xp.where(flip, -n2, n2)
    sin_lam = xp.abs(sin_lam)
    frame = xp.stack([n1, n2, xp.cross(n1, n2)])
    upper = cos_lam >= 0
    h_cos = xp.where(upper, 1.0 + cos_lam, sin_lam)
    h_sin = xp.where(upper, sin_lam, 1.0 - cos_lam)
    if concrete:
        return _rows(frame, True), (float(h_cos), float(h_sin)), bool(flip)
    return _rows(frame, False), (h_cos, h_sin), flip


def _lin(*terms: tuple[Scalar, Array]) -> Array:
    """sum coef * x, skipping exact zero (Python float) coefficients and multiplying by +-1."""
    out = None
    for coef, x in terms:
        if isinstance(coef, float):
            if coef == 0.0:
                continue
            t = x if coef == 1.0 else -x if coef == -1.0 else coef * x
        else:
            t = coef * x
        out = t if out is None else out + t
    assert out is not None, "a unit axis has a nonzero entry"
    return out


def _permuted(R: Array, frame, h):
    """Bernardes & Viollet's (a, b, c, d) of the proper Euler problem, the quaternion
    q_lam q = (a, (b, c, d) in the frame), expanded with n1.n2 = 0 (times a positive factor)."""
    q = quat_from_matrix_raw(R)
    w, v = q[..., 0], (q[..., 1], q[..., 2], q[..., 3])
    p1, p2, p3 = (_lin(*zip(row, v, strict=True)) for row in frame)
    hc, hs = h
    a = _lin((hc, w), (-hs, p2))
    b = _lin((hc, p1), (hs, p3))
    c = _lin((hc, p2), (hs, w))
    d = _lin((hc, p3), (-hs, p1))
    return q, a, b, c, d


def to_matrix_raw(angles: Array, rows: list[list[Scalar]], extrinsic: bool) -> Array:
    """Product of the three axis-angle quaternions (cos(a/2), sin(a/2) n), then one matrix."""
    factors = []
    for k in range(3):
        half = 0.5 * angles[..., k]
        s, c = sinc_cos(half * half)
        hs = half * s
        skip = [isinstance(e, float) and e == 0.0 for e in rows[k]]
        factors.append([c] + [None if z else e * hs for e, z in zip(rows[k], skip, strict=True)])
    if extrinsic:
        factors = factors[::-1]
    q = hamilton(hamilton(factors[0], factors[1]), factors[2])
    zero = jnp.zeros_like(angles[..., 0])
    return quat_to_matrix_raw(jnp.stack([zero if e is None else e for e in q], axis=-1))


def from_matrix_raw(R: Array, frame, h, flip, extrinsic: bool) -> Array:
    """The proper-Euler branch of ``so3jax._euler.from_matrix_raw`` with a1 shifted by -lam."""
    q, a, b, c, d = _permuted(R, frame, h)
    ab_sq, cd_sq = a * a + b * b, c * c + d * d
    rtol_sq = (_LOCK_RTOL_ULPS * eps(q)) ** 2
    total = ab_sq + cd_sq
    lock_zero = cd_sq <= rtol_sq * total  # raw middle angle 0 (NaN: False)
    lock_pi = ab_sq <= rtol_sq * total  # raw middle angle pi
    locked = lock_zero | lock_pi
    # Outer angles as the arguments of (a + ib)(c -+ id); at lock a0 carries the
    # determined combination and a2 = 0 (double where: finite atan2 inputs).
    diff_y, diff_x = b * c - a * d, a * c + b * d
    sum_y, sum_x = b * c + a * d, a * c - b * d
    locked_y = jnp.where(lock_zero, 2.0 * a * b, (-2.0 if extrinsic else 2.0) * c * d)
    locked_x = jnp.where(lock_zero, a * a - b * b, c * c - d * d)
    if extrinsic:
        (first_y, first_x), (third_y, third_x) = (diff_y, diff_x), (sum_y, sum_x)
    else:
        (first_y, first_x), (third_y, third_x) = (sum_y, sum_x), (diff_y, diff_x)
    first_y = jnp.where(locked, locked_y, first_y)
    first_x = jnp.where(locked, locked_x, first_x)
    third_y = jnp.where(locked, 0.0, third_y)
    third_x = jnp.where(locked, 1.0, third_x)
    # a1 = 2 atan2(|cd|, |ab|) - lam, as one atan2 of (|ab|, |cd|) turned by -lam/2.
    hc, hs = h
    ab, cd = safe_sqrt(ab_sq), safe_sqrt(cd_sq)
    middle = 2.0 * atan2(_lin((hc, cd), (-hs, ab)), _lin((hc, ab), (hs, cd)))
    if isinstance(flip, bool):
        middle = -middle if flip else middle
    else:
        middle = jnp.where(flip, -middle, middle)
    return jnp.stack([_atan2_pi(first_y, first_x), middle, _atan2_pi(third_y, third_x)], axis=-1)


def lock_distance_raw(R: Array, frame, h) -> Array:
    """Distance of a1 from its nearest singular value, radians."""
    _, a, b, c, d = _permuted(R, frame, h)
    ab_sq, cd_sq = a * a + b * b, c * c + d * d
    return 2.0 * atan2(jnp.sqrt(jnp.minimum(ab_sq, cd_sq)), jnp.sqrt(jnp.maximum(ab_sq, cd_sq)))


# ---------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------


def to_matrix_davenport(
    angles: Real[ArrayLike, "*batch 3"], axes: AxesLike, order: str = "extrinsic"
) -> Float[Array, "*batch 3 3"]:
    r"""Rotation matrix of Davenport angles (scipy's ``Rotation.from_davenport``).

    Extrinsic: R = R_n3(a2) R_n2(a1) R_n1(a0); intrinsic: R = R_n1(a0) R_n2(a1) R_n3(a2),
    with R_n(t) the counter-clockwise rotation by t about the unit axis n. For the rows
    e_x, e_y, e_z it equals ``to_matrix(angles, "xyz")`` (extrinsic) or "XYZ" (intrinsic).

    Args:
        angles: angles in radians, shape (..., 3), in the order of the axes.
        axes: rows n1, n2, n3, shape (3, 3), normalised here. Concrete axes are
            checked at trace time: a zero row, or n2 not orthogonal to n1 and n3 (dot
            products of the normalised rows above 1e-7, or 4 ulp of lower-precision
            axes), raises ``ValueError``. Traced axes (an argument of a jitted
            function) are not checked: a zero row gives NaN, and angles of
            non-orthogonal ones do not rebuild R.
        order: "extrinsic" (or "e") or "intrinsic" (or "i").

    Returns:
        Rotation matrices, shape (..., 3, 3), of the dtype of ``angles``.

    Examples:
        >>> angles = jnp.array([0.1, 0.2, 0.3])
        >>> R = so3.euler.to_matrix_davenport(angles, jnp.eye(3))
        >>> print(bool(jnp.allclose(R, so3.euler.to_matrix(angles, "xyz"), atol=1e-6)))
        True
        >>> axes = jnp.array([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 1.0]])
        >>> R = so3.euler.to_matrix_davenport(angles, axes)
        >>> print(so3.euler.from_matrix_davenport(R, axes).round(4))
        [0.1 0.2 0.3]
    """
    fn = "euler.to_matrix_davenport"
    extrinsic = _parse_order(fn, order)
    (angles,), dtype = prepare(fn, ("angles", angles, (3,)))
    n, concrete = _geometry(fn, axes, angles.dtype)
    return to_matrix_raw(angles, _rows(n, concrete), extrinsic).astype(dtype)


def from_matrix_davenport(
    R: Real[ArrayLike, "*batch 3 3"], axes: AxesLike, order: str = "extrinsic"
) -> Float[Array, "*batch 3"]:
    r"""Davenport angles of a rotation matrix, the inverse of ``to_matrix_davenport``.

    The reduction of scipy's ``as_davenport``: with lam = atan2(n3.(n1 x n2), n1.n3) (for
    the intrinsic order the axes reversed), R_n2(lam) R is the Euler rotation "xyx" in
    the frame (n1, n2, n1 x n2) with middle angle a1 + lam, solved as in ``from_matrix``
    (unit quaternion, Bernardes & Viollet, ``atan2`` only).

    Ranges (scipy's): a0, a2 in (-pi, pi] (scipy gives -pi or pi there); a1 in
    [-lam, pi - lam] for lam >= 0 and in [-pi - lam, -lam] for lam < 0, an interval of
    length pi (lam is negated with n2). For the Euler conventions this is [-pi/2, pi/2]
    (Tait-Bryan) and [0, pi] (proper); for n3 = n1 it is [0, pi], for n3 = -n1 [-pi, 0].

    Gimbal lock (a1 at an end of its range, where the first and the third rotation
    line up), to rounding as in ``from_matrix``: a2 = 0 and a0 carries the determined
    combination, as in scipy; values and gradients are finite there (double where). With
    axes off the coordinate axes a locked matrix is locked only to rounding, and may be
    solved by the generic formula: the angles then rebuild the rotation as accurately,
    but a0, a2 are individually determined only to about eps / distance.

    Args:
        R: rotation matrices, shape (..., 3, 3).
        axes: rows n1, n2, n3, shape (3, 3), normalised here. Concrete axes are
            checked at trace time: a zero row, or n2 not orthogonal to n1 and n3 (dot
            products of the normalised rows above 1e-7, or 4 ulp of lower-precision
            axes), raises ``ValueError``. Traced axes (an argument of a jitted
            function) are not checked: a zero row gives NaN, and angles of
            non-orthogonal ones do not rebuild R.
        order: "extrinsic" (or "e") or "intrinsic" (or "i").

    Returns:
        Angles in radians, shape (..., 3), of the dtype of ``R``.

    References:
        Shuster & Markley 2003, "Generalization of the Euler angles", J. Astronautical
        Sciences 51(2); Bernardes & Viollet 2022, PLoS ONE 17(11): e0276302.

    Examples:
        >>> R = so3.rz(0.3) @ so3.ry(0.2) @ so3.rx(0.1)
        >>> print(so3.euler.from_matrix_davenport(R, jnp.eye(3)).round(4))  # "xyz"
        [0.1 0.2 0.3]
        >>> axes = jnp.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.6, 0.8]])
        >>> R = so3.euler.to_matrix_davenport(jnp.array([0.5, -0.4, 1.2]), axes, "intrinsic")
        >>> print(so3.euler.from_matrix_davenport(R, axes, "intrinsic").round(4))
        [ 0.5 -0.4  1.2]
    """
    fn = "euler.from_matrix_davenport"
    extrinsic = _parse_order(fn, order)
    (R,), dtype = prepare(fn, ("R", R, (3, 3)))
    n, concrete = _geometry(fn, axes, R.dtype)
    frame, h, flip = _frame(n, concrete, extrinsic)
    return from_matrix_raw(R, frame, h, flip, extrinsic).astype(dtype)


def is_gimbal_locked_davenport(
    R: Real[ArrayLike, "*batch 3 3"],
    axes: AxesLike,
    order: str = "extrinsic",
    atol: float | None = None,
) -> Bool[Array, "*batch"]:
    r"""Whether the middle Davenport angle of R is within ``atol`` of an end of its range.

    As ``is_gimbal_locked``, on the Euler problem of ``from_matrix_davenport``: the
    distance 2 atan2(min(|(a, b)|, |(c, d)|), max(...)), accurate to rounding; NaN
    gives False. Traceable.

    Args:
        R: rotation matrices, shape (..., 3, 3).
        axes: rows n1, n2, n3, shape (3, 3), normalised here. Concrete axes are
            checked at trace time: a zero row, or n2 not orthogonal to n1 and n3 (dot
            products of the normalised rows above 1e-7, or 4 ulp of lower-precision
            axes), raises ``ValueError``. Traced axes (an argument of a jitted
            function) are not checked: a zero row gives NaN, and angles of
            non-orthogonal ones do not rebuild R.
        order: "extrinsic" (or "e") or "intrinsic" (or "i").
        atol: tolerance in radians; default sqrt(eps) of the dtype (3.5e-4 float32,
            1.5e-8 float64).

    Returns:
        Booleans, shape (...).

    Examples:
        >>> axes = jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 1.0]])
        >>> R = so3.euler.to_matrix_davenport(jnp.array([0.3, -jnp.pi / 4, 0.1]), axes)
        >>> print(so3.euler.is_gimbal_locked_davenport(R, axes))
        True
    """
    fn = "euler.is_gimbal_locked_davenport"
    extrinsic = _parse_order(fn, order)
    R = jnp.asarray(R)
    check_shape(fn, "R", R, (3, 3))
    dtype = float_dtype(R)
    R = R.astype(compute_dtype(dtype))
    n, concrete = _geometry(fn, axes, R.dtype)
    frame, h, _ = _frame(n, concrete, extrinsic)
    tol = default_atol(dtype) if atol is None else atol
    return lock_distance_raw(R, frame, h) <= tol
