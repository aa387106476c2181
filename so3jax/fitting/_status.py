r"""The result of a pose fit, and the checks that decide whether it is a success.

A solver that stops on a small step has *converged*; that is not yet an answer. A fit
*succeeds* only when, in this order of precedence:

1. the data determine the pose (enough points of positive weight, not collinear),
2. the start was a rotation,
3. the solver converged,
4. (cameras) every point of positive weight is in front of the camera,
5. no pose known to the fit has a lower cost: the closed-form estimate (Kabsch for
   3D-3D, ``solve_pnp`` for pinhole cameras) is evaluated, and a converged fit whose
   cost exceeds it is a ``local_minimum``,
6. where the noise level sigma is given (``FitOptions.noise``), the robust RMS residual,
   sqrt(median_i |r_i|^2 / m_d) with m_d the median of chi-squared with d degrees of
   freedom (the residual's dimension), is at most ``NOISE_FACTOR`` sigma:
   ``residual_too_large`` otherwise (the data are not explained by the pose).
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from .._solvers.results import RESULTS
from .._solvers.robust import RobustLoss

# The robust RMS residual may be this many times the stated noise level: a residual of
# one point in the image has sigma^2 chi^2(2) spread, and 3 sigma is far in the tail of
# the median of any realistic n, while a wrong pose is many sigma off.
NOISE_FACTOR = 3.0
# Median of the chi-squared distribution with d degrees of freedom (2 ln 2 for d = 2).
CHI2_MEDIAN = {2: 1.3862943611198906, 3: 2.3659738843753377}
# A local minimum must cost more than the known pose by this relative margin (plus an
# absolute one at the rounding level of the residuals): equal minima reached along
# different paths differ by rounding only.
COST_MARGIN = 1e-4


class PoseFit(eqx.Module):
    """The fitted poses of a batch of problems (every field has the batch shape in front).

    Attributes:
        R: rotations, shape (..., 3, 3).
        t: translations, shape (..., 3).
        result: per-problem outcome, a ``so3jax.fitting.RESULTS`` item: ``successful``,
            ``nonlinear_max_steps_reached``, ``nonfinite``, ``underdetermined`` (too few
            points, or collinear ones), ``invalid_start`` (R0 is not a rotation; the
            solve started from its projection, and R is a rotation all the same),
            ``behind_camera`` (``fit_camera_pose``: a cheirality failure),
            ``local_minimum`` (converged, but the closed-form pose costs less) or
            ``residual_too_large`` (converged, but the robust RMS residual exceeds
            ``NOISE_FACTOR`` times ``FitOptions.noise``).
        converged: whether the solver itself stopped on its tolerance, shape (...):
            necessary for ``success``, not sufficient.
        steps: iterations taken (residual evaluations).
        cost: final robust cost sum_i rho(w_i |r_i|^2).
    """

    R: Array
    t: Array
    result: RESULTS
    converged: Array
    steps: Array
    cost: Array

    @property
    def success(self) -> Array:
        """``result == RESULTS.successful``, shape (...)."""
        return self.result == RESULTS.successful


def collinear(X: Array, weights: Array) -> Array:
    """True if the points of positive weight are fewer than 3 or lie on one line.

    The test measures distances from the principal axis on the points themselves, not
    on squared moments (whose rounding hides a width below sqrt(eps) of the length),
    against 16 eps of the cloud's extent."""
    used = weights > 0
    count = jnp.sum(used)
    w = used.astype(X.dtype)
    centre = (w @ X) / jnp.maximum(count, 1).astype(X.dtype)
    C = (X - centre[None, :]) * w[:, None]
    _, vectors = jnp.linalg.eigh(C.T @ C)
    axis = vectors[:, -1]
    off_axis = C - (C @ axis)[:, None] * axis[None, :]
    extent = jnp.max(jnp.abs(C), initial=0)
    width = jnp.max(jnp.abs(off_axis), initial=0)
    return (count < 3) | (width <= 16 * jnp.finfo(X.dtype).eps * extent)


def robust_cost(residual_fn: Callable, args: tuple, loss: RobustLoss) -> Callable:
    """y -> sum_k rho(|r_k|^2) of a residual function with (n, d) blocks."""

    def cost(y):
        r = residual_fn(y, args)
        return jnp.sum(loss.rho(jnp.sum(r * r, axis=-1)))

    return cost


def robust_sigma(residual: Array, weights: Array) -> Array:
    """sqrt(median |r_i|^2 / m_d) over the points of positive weight: the noise level
    per coordinate of (n, d) residuals with Gaussian noise, robust to half of them
    being outliers. NaN when no point has positive weight."""
    squared = jnp.sum(residual * residual, axis=-1)
    squared = jnp.where(weights > 0, squared, jnp.nan)
    return jnp.sqrt(jnp.nanmedian(squared) / CHI2_MEDIAN[residual.shape[-1]])


def outcome(
    sol,
    *,
    start_ok: Array,
    determined: Array,
    geometric: Callable,
    cost: Callable,
    known_pose: tuple[Array, Array],
    residual: Callable,
    weights: Array,
    noise: float | None,
    scale: Array,
) -> PoseFit:
    """The ``PoseFit`` of one solve, with the checks the solver cannot make itself.

    ``known_pose`` is the closed-form estimate that certifies a local minimum, ``scale``
    the magnitude of the observations (for the rounding margin of the cost)."""
    R, t = sol.value
    result = RESULTS.promote(sol.result)
    converged = result == RESULTS.successful
    final_cost = cost((R, t))
    known_cost = cost(known_pose)
    n = weights.shape[0]
    floor = n * (64 * jnp.finfo(scale.dtype).eps * scale) ** 2
    beaten = final_cost > known_cost * (1 + COST_MARGIN) + floor

    checks = [
        (geometric(R, t), RESULTS.behind_camera),
        (~beaten, RESULTS.local_minimum),
    ]
    if noise is not None:
        sigma = robust_sigma(residual((R, t)), weights)
        checks.append((sigma <= NOISE_FACTOR * noise, RESULTS.residual_too_large))
    # The first failed check wins: apply them from the last to the first.
    for ok, failure in reversed(checks):
        demoted = RESULTS.where(ok, result, failure)
        result = RESULTS.where(converged, demoted, result)
    result = RESULTS.where(start_ok, result, RESULTS.invalid_start)
    result = RESULTS.where(determined, result, RESULTS.underdetermined)
    return PoseFit(R, t, result, converged, sol.stats["num_steps"], final_cost)
