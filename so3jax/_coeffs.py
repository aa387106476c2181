r"""The functions of theta with a removable singularity, each as a function of theta^2.

Every function here is smooth in ``theta_sq`` and is evaluated with a Taylor branch
up to theta^4 below a cutoff taken from ``jnp.finfo`` and the closed form above it,
in the double-``where`` pattern (see ``_numerics.taylor_where``), so the value and
its first and second derivatives are finite and right at 0.

Cutoffs (in theta^2). For a closed form without cancellation (sin t / t) the closed
form's derivative loses about eps / theta^2 relative accuracy while the Taylor
branch's derivative errs by about theta^4; ``10 eps^(1/3)`` balances them. For a
closed form with cancellation ((t - sin t) / t^3, the J^-1 coefficient) the value
itself loses eps / theta^2, so the cutoff is ``10 eps^(1/4)``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from ._numerics import eps, taylor_where


def _cutoff_plain(x: Array) -> float:
    return 10.0 * eps(x) ** (1.0 / 3.0)


def _cutoff_cancelling(x: Array) -> float:
    return 10.0 * eps(x) ** 0.25


def sinc(theta_sq: Array) -> Array:
    """sin(t) / t, as a function of t^2. Taylor: 1 - t^2/6 + t^4/120."""

    def closed(x):
        t = jnp.sqrt(x)
        return jnp.sin(t) / t

    return taylor_where(
        theta_sq, _cutoff_plain(theta_sq), lambda x: 1.0 - x / 6.0 + x * x / 120.0, closed
    )


def sinc_half(theta_sq: Array) -> Array:
    """sin(t/2) / t, as a function of t^2: 0.5 sinc(t^2 / 4). Taylor: 1/2 - t^2/48 + t^4/3840."""
    return 0.5 * sinc(0.25 * theta_sq)


def versine_over_sq(theta_sq: Array) -> Array:
    """(1 - cos t) / t^2 = 2 sin^2(t/2) / t^2, as a function of t^2. Taylor: 1/2 - t^2/24 + t^4/720.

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


def sin_remainder_over_cube(theta_sq: Array) -> Array:
    """(t - sin t) / t^3, as a function of t^2. Taylor: 1/6 - t^2/120 + t^4/5040."""

    def closed(x):
        t = jnp.sqrt(x)
        return (t - jnp.sin(t)) / (x * t)

    return taylor_where(
        theta_sq,
        _cutoff_cancelling(theta_sq),
        lambda x: 1.0 / 6.0 - x / 120.0 + x * x / 5040.0,
        closed,
    )


def jacobian_inverse_coeff(theta_sq: Array) -> Array:
    """(1 - (t/2) cot(t/2)) / t^2, as a function of t^2. Taylor: 1/12 + t^2/720 + t^4/30240.

    The [w]x^2 coefficient of the inverse SO(3) Jacobians; finite on [0, 2 pi).
    The closed form uses cot(t/2) = cos(t/2) / sin(t/2), accurate up to t = pi
    (unlike (1 + cos t) / (2 t sin t), which is 0/0 there).
    """

    def closed(x):
        half = 0.5 * jnp.sqrt(x)
        return (1.0 - half * jnp.cos(half) / jnp.sin(half)) / x

    return taylor_where(
        theta_sq,
        _cutoff_cancelling(theta_sq),
        lambda x: 1.0 / 12.0 + x / 720.0 + x * x / 30240.0,
        closed,
    )


def atan_ratio(s_sq: Array, c: Array) -> Array:
    """atan2(s, c) / s for s >= 0, as a function of s^2 and c. Taylor in x^2 = s^2/c^2.

    The half-angle of a quaternion (c, v) is atan2(|v|, c); this ratio turns its
    vector part into the rotation vector without dividing by |v|. For c > 0 and
    s^2 << c^2: (1/c) (1 - x^2/3 + x^4/5). At c = 0 it is pi / (2 s). For c < 0 and
    s -> 0 it diverges (the log of a negative real quaternion has no unique axis).
    """
    small = (c > 0) & (s_sq < (eps(s_sq) ** (1.0 / 3.0)) * (c * c))
    c_safe = jnp.where(small, c, 1.0)
    x_sq = s_sq / (c_safe * c_safe)
    taylor = (1.0 - x_sq / 3.0 + x_sq * x_sq / 5.0) / c_safe
    s_safe = jnp.sqrt(jnp.where(small, 1.0, s_sq))
    return jnp.where(small, taylor, jnp.arctan2(s_safe, c) / s_safe)
