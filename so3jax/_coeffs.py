r"""The functions of theta with a removable singularity, each as a function of theta^2.

Every function here is smooth in ``x = theta^2`` and is evaluated with its Taylor
polynomial of degree 4 in x (theta^8) below a cutoff taken from ``jnp.finfo`` and the
closed form above it, in the double-``where`` pattern (see ``_numerics.taylor_where``),
so the value and its first and second derivatives are finite and right at 0.

Cutoffs. The Taylor branch's first derivative errs by about 5 |c5| x^4 (c5 the first
dropped coefficient); the closed form's first derivative errs by about eps |c0| / x
when the formula has no cancellation (sin t / t), and by eps / x^2 when it has
((t - sin t) / t^3, the J^-1 coefficient). The cutoff is where the two meet, so the
first derivative (and with it the value) is accurate on both sides; it is computed
per dtype from ``jnp.finfo``.
"""

from __future__ import annotations

from typing import cast

import jax.numpy as jnp
from jax import Array

from ._numerics import eps, taylor_where


def _polynomial(x: Array, coeffs: tuple[float, ...]) -> Array:
    """c0 + c1 x + c2 x^2 + ... by Horner's rule, on the raw x (exact derivatives)."""
    out = coeffs[-1]
    for c in reversed(coeffs[:-1]):
        out = c + x * out
    return cast(Array, out)  # an array once x has entered (len(coeffs) > 1)


def _cutoff(x: Array, coeffs: tuple[float, ...], dropped: float, cancelling: bool) -> float:
    """The x below which the Taylor branch is used (see the module docstring)."""
    power = 1.0 / (6.0 if cancelling else 5.0)
    return (eps(x) * abs(coeffs[0]) / (5.0 * abs(dropped))) ** power


_SINC = (1.0, -1.0 / 6, 1.0 / 120, -1.0 / 5040, 1.0 / 362880)
_SINC_DROPPED = -1.0 / 39916800


def sinc(theta_sq: Array) -> Array:
    """sin(t) / t, as a function of t^2. Taylor: 1 - t^2/6 + t^4/120 - t^6/5040 + t^8/362880."""

    def closed(x):
        t = jnp.sqrt(x)
        return jnp.sin(t) / t

    cutoff = _cutoff(theta_sq, _SINC, _SINC_DROPPED, cancelling=False)
    return taylor_where(theta_sq, cutoff, lambda x: _polynomial(x, _SINC), closed)


def sinc_half(theta_sq: Array) -> Array:
    """sin(t/2) / t, as a function of t^2: 0.5 sinc(t^2 / 4). Taylor: 1/2 - t^2/48 + ..."""
    return 0.5 * sinc(0.25 * theta_sq)


def versine_over_sq(theta_sq: Array) -> Array:
    """(1 - cos t) / t^2 = 2 sin^2(t/2) / t^2, as a function of t^2. Taylor: 1/2 - t^2/24 + ...

    Written as 2 (sin(t/2) / t)^2, which has no cancellation anywhere.
    """
    h = sinc_half(theta_sq)
    return 2.0 * h * h


def cos_from_sq(theta_sq: Array) -> Array:
    """cos(t), as a function of t^2, written 1 - t^2 (1 - cos t)/t^2 (smooth at 0)."""
    return 1.0 - theta_sq * versine_over_sq(theta_sq)


def cos_half(theta_sq: Array) -> Array:
    """cos(t/2), as a function of t^2 (smooth at 0)."""
    return cos_from_sq(0.25 * theta_sq)


_SIN_REMAINDER = (1.0 / 6, -1.0 / 120, 1.0 / 5040, -1.0 / 362880, 1.0 / 39916800)
_SIN_REMAINDER_DROPPED = -1.0 / 6227020800


def sin_remainder_over_cube(theta_sq: Array) -> Array:
    """(t - sin t) / t^3, as a function of t^2. Taylor: 1/6 - t^2/120 + t^4/5040 - ..."""

    def closed(x):
        t = jnp.sqrt(x)
        return (t - jnp.sin(t)) / (x * t)

    cutoff = _cutoff(theta_sq, _SIN_REMAINDER, _SIN_REMAINDER_DROPPED, cancelling=True)
    return taylor_where(theta_sq, cutoff, lambda x: _polynomial(x, _SIN_REMAINDER), closed)


# sum_{n>=1} (-1)^(n+1) B_2n t^(2n-2) / (2n)!, B the Bernoulli numbers.
_JINV = (1.0 / 12, 1.0 / 720, 1.0 / 30240, 1.0 / 1209600, 1.0 / 47900160)
_JINV_DROPPED = 691.0 / 1307674368000


def jacobian_inverse_coeff(theta_sq: Array) -> Array:
    """(1 - (t/2) cot(t/2)) / t^2, as a function of t^2. Taylor: 1/12 + t^2/720 + t^4/30240 + ...

    The [w]x^2 coefficient of the inverse SO(3) Jacobians; finite on [0, 2 pi).
    The closed form uses cot(t/2) = cos(t/2) / sin(t/2), accurate up to t = pi
    (unlike (1 + cos t) / (2 t sin t), which is 0/0 there).
    """

    def closed(x):
        half = 0.5 * jnp.sqrt(x)
        return (1.0 - half * jnp.cos(half) / jnp.sin(half)) / x

    cutoff = _cutoff(theta_sq, _JINV, _JINV_DROPPED, cancelling=True)
    return taylor_where(theta_sq, cutoff, lambda x: _polynomial(x, _JINV), closed)


_ATAN = (1.0, -1.0 / 3, 1.0 / 5, -1.0 / 7, 1.0 / 9)
_ATAN_DROPPED = -1.0 / 11


def atan_ratio(s_sq: Array, c: Array) -> Array:
    """atan2(s, c) / s for s >= 0, as a function of s^2 and c. Taylor in x^2 = s^2/c^2.

    The half-angle of a quaternion (c, v) is atan2(|v|, c); this ratio turns its
    vector part into the rotation vector without dividing by |v|. For c > 0 and
    s^2 << c^2: (1/c) (1 - x^2/3 + x^4/5 - ...). At c = 0 it is pi / (2 s). For c < 0 and
    s -> 0 it diverges (the log of a negative real quaternion has no unique axis).
    """
    cutoff = _cutoff(s_sq, _ATAN, _ATAN_DROPPED, cancelling=False)
    small = (c > 0) & (s_sq < cutoff * (c * c))
    c_safe = jnp.where(small, c, 1.0)
    taylor = _polynomial(s_sq / (c_safe * c_safe), _ATAN) / c_safe
    s_safe = jnp.sqrt(jnp.where(small, 1.0, s_sq))
    return jnp.where(small, taylor, jnp.arctan2(s_safe, c) / s_safe)
