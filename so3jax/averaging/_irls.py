r"""Reweighted Gauss-Newton on SO(3)^n: the refinement loop of ``average_rotations``.

Each iteration computes the world-frame residuals r_k = log(R_i R_k R_j^T), reweights
the edges by the loss, w_k rho'(s_k) ds_k / d(theta_k^2), and takes one Gauss-Newton
step: (L_w + G) x = -g with the exact gradient g (see ``_residuals``), R <- exp(x) R.

With a robust loss the iterations run in three stages:

0. the L1 loss (Chatterjee and Govindu's L1-IRLS, safe from any start), until an
   iteration moves the rotations by less than a tenth of the noise level sigma (rms;
   at most ``l1_iterations``): on view graphs with a long, weakly tied band of cameras
   a few L1 iterations leave parts of it where the redescending loss then keeps them;
1. the chosen loss. When its scale is not given it follows the data: the noise level
   sigma is estimated from the residual angles (``noise_level``), the target scale is
   6 sigma, and the scale starts at 4 times the target and shrinks by 0.7 per iteration
   to it (graduated non-convexity: the first iterations see a nearly convex loss);
2. once the robust stage has settled to 1e-3 radians, the refit: least squares on the
   edges whose error is below 7 sigma, re-chosen every iteration from that fit's own
   residuals (all edges to start with when the robust stage flagged under 2%).
   Reweighting with a redescending loss converges linearly, slowly at the few barely
   determined nodes; the refit converges like Gauss-Newton, and its answer is the
   least-squares solution on the inliers (a clean graph gets least squares).
   ``refit=False`` keeps the robust M-estimate instead.

A stage, and the loop, ends when an iteration moves the rotations by at most its
tolerance in rms and by at most 100 times it anywhere (relative to each component's
anchor: a common rotation is only the gauge).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

import so3jax as so3

from .._solvers.robust import LossKind, RobustLoss
from ._residuals import edge_residuals

# The median of |e| for e ~ N(0, sigma^2 I_3) is this many sigmas (the chi distribution).
MEDIAN_CHI3 = 1.5382
SCALE_PER_SIGMA = 6.0
# The refit starts when the robust stage moves less than this (radians rms), and keeps
# the edges whose error is below OUTLIER_SIGMAS sigma.
REFIT_AT, OUTLIER_SIGMAS = 1e-3, 7.0
# The L1 stage ends when it moves less than this many sigmas (rms), or at its cap.
L1_SETTLED = 0.1
# A refit that finds at least this share of inliers starts from all the edges.
CLEAN_SHARE = 0.98
TRIM, TRIM_STEPS = 5.0, 3
ANNEAL_START, ANNEAL_RATE = 4.0, 0.7


def squared_norm(theta: Array, cost: str) -> Array:
    """s = theta^2 (geodesic) or 4 sin^2(theta / 2) (chordal): both ≈ theta^2."""
    if cost == "geodesic":
        return theta * theta
    half = jnp.sin(theta / 2)
    return 4 * half * half


def chain_factor(theta: Array, cost: str) -> Array:
    """ds / d(theta^2): 1, or sin(theta) / theta for the chordal s (smooth at 0)."""
    if cost == "geodesic":
        return jnp.ones_like(theta)
    return jnp.sinc(theta / jnp.pi)


def masked_median(values: Array, mask: Array, steps: int = 40) -> Array:
    """Median of the non-NaN ``values[mask]`` (NaN when there are none), without a sort.

    A sort of m values costs far more than the few dozen passes over them of a bisection
    on the value range: each order statistic k is bracketed by count(v <= t) >= k, then
    snapped to the largest value at or below the bracket's top (exact once the bracket
    is narrower than the gap between neighbouring values)."""
    mask = mask & ~jnp.isnan(values)
    count = jnp.sum(mask, dtype=jnp.int32)
    ranks = jnp.stack([(count + 1) // 2, count // 2 + 1])  # the two middle ones, 1-based
    low = jnp.min(jnp.where(mask, values, jnp.inf))
    high = jnp.max(jnp.where(mask, values, -jnp.inf))

    def halve(_, bracket):
        lo, hi = bracket
        mid = lo + (hi - lo) / 2
        enough = jnp.sum(mask[:, None] & (values[:, None] <= mid[None, :]), axis=0) >= ranks
        return jnp.where(enough, lo, mid), jnp.where(enough, mid, hi)

    start = (jnp.full(2, low, values.dtype), jnp.full(2, high, values.dtype))
    _, hi = jax.lax.fori_loop(0, steps, halve, start)
    below = mask[:, None] & (values[:, None] <= hi[None, :])
    order_stats = jnp.max(jnp.where(below, values[:, None], -jnp.inf), axis=0)
    return jnp.where(count > 0, jnp.mean(order_stats), jnp.nan)


def noise_level(theta: Array, active: Array) -> Array:
    """sigma (radians per axis) of the inlier residual angles of the active edges.

    From the median angle, then a few fixed-point steps of the rms of the angles below
    TRIM sigma (sigma^2 = mean(theta^2) / 3 for 3D Gaussian noise): the median alone
    underestimates sigma when the noise varies from edge to edge (pose graphs whose
    odometry is tighter than their loop closures), the trimmed rms follows the bulk of
    the residuals and still leaves out outliers far beyond it."""
    median = masked_median(theta, active)
    sigma = jnp.where(jnp.isfinite(median), median / MEDIAN_CHI3, 0.0)
    for _ in range(TRIM_STEPS):
        inside = active & (theta < TRIM * sigma)
        count = jnp.sum(inside, dtype=theta.dtype)
        mean_sq = jnp.sum(jnp.where(inside, theta * theta, 0)) / jnp.maximum(count, 1)
        sigma = jnp.where(jnp.any(inside), jnp.sqrt(mean_sq / 3), sigma)
    return sigma


class Schedule(NamedTuple):
    """What the loop needs to know: static kind and cost, scales, tolerances."""

    cost: str
    loss: LossKind
    scale: float | None  # None: from the data, annealed
    l1_iterations: int
    l1_scale: float
    refit: bool
    max_iterations: int
    tol: float


class LoopState(NamedTuple):
    R: Array
    r: Array  # the edge residuals at R
    noise: Array  # their noise level (``noise_level``)
    k: Array
    robust_k: Array  # iterations of stage 1 so far (the annealing clock)
    stage: Array  # 0: L1, 1: the loss, 2: least squares on the inliers
    inliers: Array
    done: Array
    history: Array
    solves_ok: Array
    linear_steps: Array
    scale: Array


def _angles(r: Array) -> Array:
    return jnp.sqrt(jnp.sum(r * r, axis=-1))


def loss_at(schedule: Schedule, scale: Array) -> RobustLoss:
    return RobustLoss(schedule.loss, scale)


def reweighted_gauss_newton(
    R: Array,
    edges: Array,
    R_rel: Array,
    base: Array,
    labels: Array,
    schedule: Schedule,
    solve: Callable[[Array, Array, Array], tuple[Array, Array, Array]],
) -> LoopState:
    """Run the loop from R (see the module docstring); ``labels`` are the components'
    anchors (``component_labels``); ``solve(w, b, undamped)`` returns (x, converged,
    iterations) for the (grounded, damped) Laplacian system L_w x = b, ``undamped``
    true outside the redescending stage (only weightless nodes damped)."""
    n, dtype = R.shape[0], R.dtype
    i, j = edges[:, 0], edges[:, 1]
    active = base > 0
    robust = schedule.loss is not None
    l1_iterations = schedule.l1_iterations if robust else 0
    l1 = RobustLoss("l1", schedule.l1_scale)
    floor = 10 * float(jnp.finfo(dtype).eps) ** 0.5

    def target_scale(noise):
        if schedule.scale is not None:
            return jnp.asarray(schedule.scale, dtype)
        return jnp.maximum(SCALE_PER_SIGMA * noise, floor)

    def objective(theta, scale, stage, inliers):
        s = squared_norm(theta, schedule.cost)
        robust_cost = jnp.sum(base * loss_at(schedule, scale).rho(s))
        return jnp.where(stage == 2, jnp.sum(jnp.where(inliers, base * s, 0)), robust_cost)

    def cond(state: LoopState):
        return (state.k < schedule.max_iterations) & ~state.done

    def body(state: LoopState) -> LoopState:
        r = state.r
        theta = _angles(r)
        s = squared_norm(theta, schedule.cost)
        if schedule.scale is None:
            # Re-estimated while annealing (and at the first settled iteration), then
            # frozen: a scale that keeps following the residuals moves the fixed point.
            factor = ANNEAL_START * ANNEAL_RATE ** state.robust_k.astype(dtype)
            scale = jnp.where(
                factor > ANNEAL_RATE,
                target_scale(state.noise) * jnp.maximum(factor, 1.0),
                state.scale,
            )
            settled = factor <= 1
        else:
            scale = jnp.asarray(schedule.scale, dtype)
            settled = jnp.array(True)
        kernel = jnp.where(state.stage == 0, l1.weight(s), loss_at(schedule, scale).weight(s))
        kernel = jnp.where(state.stage == 2, state.inliers.astype(dtype), kernel)
        w = base * kernel * chain_factor(theta, schedule.cost)
        flow = w[:, None] * r
        g = jax.ops.segment_sum(flow, i, num_segments=n) - jax.ops.segment_sum(
            flow, j, num_segments=n
        )
        x, ok, used = solve(w, -g, state.stage != 1)
        R_new = so3.lplus(state.R, x)
        r_new = edge_residuals(R_new, edges, R_rel)
        theta_new = _angles(r_new)
        # Once per iteration (each of its uses below would otherwise compile a copy).
        noise_new = noise_level(theta_new, active)
        moves = _angles(x - x[labels])
        rms = jnp.sqrt(jnp.mean(moves * moves))
        peak = jnp.max(moves)

        def still(tol):
            return (rms <= tol) & (peak <= 100 * tol)

        stage, inliers = state.stage, state.inliers
        done = (stage == 2) & still(schedule.tol)
        # Stage changes.
        # The L1 stage has done its part once it moves less than a tenth of the noise:
        # the loss's scale (6 sigma) is then far above what is left to correct.
        leave_l1 = (stage == 0) & ((state.k + 1 >= l1_iterations) | still(L1_SETTLED * noise_new))
        robust_settled = (stage == 1) & settled
        if schedule.refit and robust:
            # The inliers are re-chosen at every refit iteration, from the residuals of
            # the current least-squares fit: an edge the robust stage pulled away from
            # comes back once the fit no longer ignores it; the loop ends on a fit whose
            # own residuals confirm its inlier set.
            start_refit = robust_settled & still(REFIT_AT)
            refitting = start_refit | (stage == 2)
            new_inliers = jnp.where(
                refitting, active & (theta_new < OUTLIER_SIGMAS * noise_new), inliers
            )
            done = done & jnp.all(new_inliers == inliers)
            # Few edges flagged: start the refit from all of them (least squares), so
            # that a clean graph ends at its least-squares solution; the re-choosing
            # then drops whatever that fit itself finds beyond OUTLIER_SIGMAS.
            share = jnp.sum(new_inliers) / jnp.maximum(jnp.sum(active), 1)  # ints: exact
            first = jnp.where(share >= CLEAN_SHARE, active, new_inliers)
            inliers = jnp.where(start_refit, first, jnp.where(refitting, new_inliers, inliers))
            stage = jnp.where(start_refit, 2, stage)
        else:
            done = done | (robust_settled & still(schedule.tol))
        stage = jnp.where(leave_l1, 1, stage)
        history = state.history.at[state.k + 1].set(objective(theta_new, scale, stage, inliers))
        return LoopState(
            R=R_new,
            r=r_new,
            noise=noise_new,
            k=state.k + 1,
            robust_k=state.robust_k + (state.stage == 1).astype(jnp.int32),
            stage=stage,
            inliers=inliers,
            done=done | ~jnp.isfinite(rms),
            history=history,
            solves_ok=state.solves_ok & ok,
            linear_steps=state.linear_steps + used,
            scale=scale,
        )

    r0 = edge_residuals(R, edges, R_rel)
    theta0 = _angles(r0)
    noise0 = noise_level(theta0, active)
    scale0 = target_scale(noise0)
    stage0 = jnp.array((0 if l1_iterations else 1) if robust else 2, jnp.int32)
    history = jnp.full(schedule.max_iterations + 1, jnp.nan, dtype)
    state = LoopState(
        R=R,
        r=r0,
        noise=noise0,
        k=jnp.array(0, jnp.int32),
        robust_k=jnp.array(0, jnp.int32),
        stage=stage0,
        inliers=active,
        done=jnp.array(False),
        history=history.at[0].set(objective(theta0, scale0, stage0, active)),
        solves_ok=jnp.array(True),
        linear_steps=jnp.array(0, jnp.int32),
        scale=scale0,
    )
    if schedule.max_iterations == 0:  # no refinement: nothing to compile for the loop
        return state
    return jax.lax.while_loop(cond, body, state)
