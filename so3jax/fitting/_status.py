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
   ``residual_too_large`` otherwise (the data are not explained by the pose),
7. where a tolerance is given (``FitOptions.max_rotation_error``), the data single the
   rotation out within it: ``UNCERTAINTY_FACTOR`` times the predicted RMS rotation
   error is within the tolerance, and (pinhole cameras) no other local minimum of
   ``solve_pnp`` farther than the tolerance, in front of the camera, costs less than
   the fit's cost plus (``UNCERTAINTY_FACTOR`` sigma)^2 (a rival the data cannot rule
   out at that many standard deviations). ``poorly_determined`` otherwise: a pose the
   data fix only loosely, as 4 to 8 coplanar points at pixel noise, where the error
   is often far larger than the noise suggests, or the minimum found is the wrong one
   of two that explain the image equally well.

The predicted RMS rotation error is sigma sqrt(tr C_ww), C = H^{-1} the Gauss-Newton
covariance of the tangent (w, t) at the solution (H = J^T W J, the IRLS weights W of
the loss), C_ww its rotation block: the root of E |w|^2 under the linearised model,
in radians. sigma is ``FitOptions.noise`` where given, else estimated from the fit,
sqrt(sum_i |r_i|^2 / (m - 6)) over the m residual coordinates of positive weight (with
a robust loss the outliers inflate it: a conservative estimate). An estimated sigma
rests on m - 6 degrees of freedom only (2 for 4 points in an image), so the tolerance
test uses its one-sided 99% upper confidence bound instead, sqrt(RSS / chi2_{m-6}(0.01)):
with few points and no stated noise, a fit is rarely called well determined. A
rank-deficient H gives an infinite error.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from .._solvers.results import RESULTS
from .._solvers.robust import RobustLoss
from ._cholesky import factor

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
# A pose is determined within a tolerance when this many times its predicted RMS
# rotation error is within it: for the worst case, an error along one direction, the
# chance of exceeding 4 standard deviations is 6e-5.
UNCERTAINTY_FACTOR = 4.0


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
            ``local_minimum`` (converged, but the closed-form pose costs less),
            ``residual_too_large`` (converged, but the robust RMS residual exceeds
            ``NOISE_FACTOR`` times ``FitOptions.noise``) or ``poorly_determined``
            (converged, but the data do not fix the rotation within
            ``FitOptions.max_rotation_error``: ``UNCERTAINTY_FACTOR`` times
            ``rotation_error`` exceeds it, or a rival pose costs about as little).
        converged: whether the solver itself stopped on its tolerance, shape (...):
            necessary for ``success``, not sufficient.
        steps: iterations taken (residual evaluations).
        cost: final robust cost sum_i rho(w_i |r_i|^2).
        rotation_error: the predicted RMS error of R in radians, sigma sqrt(tr C_ww)
            from the Gauss-Newton covariance at the solution (module docstring); inf
            where the data do not determine the rotation.
    """

    R: Array
    t: Array
    result: RESULTS
    converged: Array
    steps: Array
    cost: Array
    rotation_error: Array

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


def rotation_variance(hess: Array) -> Array:
    """tr C_ww, the rotation block's trace of C = H^{-1} for a (6, 6) H in the tangent
    order (w, t); inf where H is not positive definite (NaN stays NaN).

    With the order (t, w) and H = L L^T, the trailing block of H^{-1} is Lw^{-T} Lw^{-1},
    Lw the trailing 3x3 block of L, so its trace is |Lw^{-1}|_F^2. Cholesky takes square
    roots of H's scale, so no product overflows the dtype."""
    order = [3, 4, 5, 0, 1, 2]
    L = factor(hess[jnp.array(order)][:, jnp.array(order)])
    Lw = [row[3:] for row in L[3:]]
    # Lw^{-1} column by column: forward substitution on the unit vectors.
    total = jnp.zeros((), hess.dtype)
    for col in range(3):
        x: list[Array] = []
        for i in range(3):
            rhs = (1.0 if i == col else 0.0) - sum(Lw[i][p] * x[p] for p in range(i))
            x.append(rhs / Lw[i][i])
        total = total + sum(v * v for v in x)
    finite = jnp.all(jnp.isfinite(hess))
    return jnp.where(jnp.isnan(total) & finite, jnp.inf, total)


def outcome(
    sol,
    *,
    start_ok: Array,
    determined: Array,
    geometric: Callable,
    cost: Callable,
    known_pose: tuple[Array, Array],
    alternatives: tuple[Array, Array] | None,
    residual: Callable,
    weights: Array,
    noise: float | None,
    max_rotation_error: float | None,
    normal_equations: Callable,
    scale: Array,
) -> PoseFit:
    """The ``PoseFit`` of one solve, with the checks the solver cannot make itself.

    ``known_pose`` is the closed-form estimate that certifies a local minimum,
    ``alternatives`` other local minima (R (k, 3, 3), t (k, 3)) or None,
    ``normal_equations(y) -> (half cost, J^T W r, J^T W J)`` those of the solver (for
    the covariance), ``scale`` the magnitude of the observations (for the rounding
    margin of the cost)."""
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
    r = residual((R, t))
    if noise is not None:
        sigma = robust_sigma(r, weights)
        checks.append((sigma <= NOISE_FACTOR * noise, RESULTS.residual_too_large))
    sigma, sigma_bound = _noise_level(r, weights, noise)
    spread = jnp.sqrt(rotation_variance(normal_equations((R, t))[2]))
    rotation_error = sigma * spread
    if max_rotation_error is not None:
        determined_within = UNCERTAINTY_FACTOR * sigma_bound * spread <= max_rotation_error
        if alternatives is not None:
            rivals = _rivals(alternatives, (R, t), max_rotation_error, geometric, cost)
            limit = final_cost + (UNCERTAINTY_FACTOR * sigma_bound) ** 2
            determined_within = determined_within & ~jnp.any(rivals <= limit)
        checks.append((determined_within, RESULTS.poorly_determined))
    # The first failed check wins: apply them from the last to the first.
    for ok, failure in reversed(checks):
        demoted = RESULTS.where(ok, result, failure)
        result = RESULTS.where(converged, demoted, result)
    result = RESULTS.where(start_ok, result, RESULTS.invalid_start)
    result = RESULTS.where(determined, result, RESULTS.underdetermined)
    steps = sol.stats["num_steps"]
    return PoseFit(R, t, result, converged, steps, final_cost, rotation_error)


def _noise_level(residual: Array, weights: Array, noise: float | None) -> tuple[Array, Array]:
    """(sigma, an upper bound of it for the tolerance test): the given noise level
    twice, or the estimate from (n, d) residuals at the solution (module docstring)
    and its one-sided 99% upper confidence bound, sqrt(RSS / chi2_k(0.01))."""
    if noise is not None:
        sigma = jnp.asarray(noise, residual.dtype)
        return sigma, sigma
    m = residual.shape[-1] * jnp.sum(weights > 0)
    dof = jnp.maximum(m - 6, 1).astype(residual.dtype)
    rss = jnp.sum(jnp.where(weights[:, None] > 0, residual * residual, 0))
    return jnp.sqrt(rss / dof), jnp.sqrt(rss / _chi2_lower_quantile(dof))


def _chi2_lower_quantile(k: Array) -> Array:
    """The 1% quantile of chi-squared with k >= 2 degrees of freedom, by Wilson and
    Hilferty's cube, floored at 1e-3 k. It is below the exact one (0.0029 for k = 2,
    exact 0.0201; 2.512 for k = 10, exact 2.558; within 1% from k = 14): a smaller
    quantile only makes the bound more conservative."""
    z = -2.3263478740408408  # the standard normal's 1% quantile
    c = 2 / (9 * k)
    cube = jnp.maximum(1 - c + z * jnp.sqrt(c), 0.1)
    return jnp.maximum(k * cube**3, 1e-3 * k)


def _rivals(alternatives, fit, tolerance: float, geometric: Callable, cost: Callable) -> Array:
    """The costs of the alternatives that are more than ``tolerance`` (radians) from the
    fitted rotation and pass the geometric check; inf for the others."""
    R_alt, t_alt = alternatives
    # tr(R^T R_alt) = 1 + 2 cos(angle between them).
    apart = jnp.einsum("ij,kij->k", fit[0], R_alt) < 1 + 2 * math.cos(tolerance)
    valid = apart & jax.vmap(geometric)(R_alt, t_alt)
    costs = jax.vmap(lambda R, t: cost((R, t)))(R_alt, t_alt)
    return jnp.where(valid & jnp.isfinite(costs), costs, jnp.inf)
