"""The options and the result of ``average_rotations``."""

from __future__ import annotations

from typing import Literal

import equinox as eqx
from jax import Array

from .._solvers.results import RESULTS
from .._solvers.robust import LossKind, check_loss

LinearSolver = Literal["auto", "direct", "cg"]


class AveragingOptions(eqx.Module):
    """Options of ``average_rotations`` (immutable and hashable: equal options reuse the
    compiled solver).

    Attributes:
        cost: ``"geodesic"`` (sum of squared angles) or ``"chordal"`` (the Frobenius
            form, which gtsam's Shonan averaging certifies).
        loss: robust loss of each edge: ``"geman_mcclure"`` (default), ``"cauchy"``,
            ``"huber"``, ``"l1"``, ``"l_half"``, or ``None`` (least squares).
        loss_scale: the loss's scale c in radians; None (default): 6 sigma, with sigma
            estimated from the residuals every iteration and the scale annealed from
            4 times that (see ``_irls``).
        l1_iterations: with a loss, iterations of the L1 loss first, at most (0: none);
            the L1 stage ends earlier once an iteration moves the rotations by less
            than a tenth of the estimated noise level (rms).
        l1_scale: the L1 loss's smoothing scale, radians (pseudo-Huber below it).
        cycle_weights: with a loss, weight the initialisation by cycle consistency.
        refit: with a loss, finish with least squares on the edges within 7 sigma
            (``_irls``); False: the robust M-estimate of the loss itself.
        refine: run the refinement (False: the initialisation only).
        max_iterations: reweighted Gauss-Newton iterations at most.
        tol: stop when an iteration moves the rotations by at most this (radians) rms
            and none by more than 100 tol (once the scale has settled); None: 1e-10
            (float64) or 1e-6 (float32) when the loop ends in least squares (no loss,
            or the refit), 1e-6 or 1e-5 for a robust M-estimate (``refit=False``),
            whose reweighting converges linearly.
        linear_solver: ``"direct"`` (dense Cholesky), ``"cg"`` (conjugate gradients,
            matrix-free) or ``"auto"`` (direct up to 300 nodes).
        cg_rtol: relative residual of each CG solve; None: the initialisation to 1e-10
            (float64) or 1e-5 (float32, a few hundred eps: a tighter test can stall on
            rounding), the Gauss-Newton steps to 1e-3 (inexact Newton: the loop's
            convergence test on the moves, and its fixed point, are unchanged).
        cg_max_steps: CG iterations per solve at most.
    """

    cost: Literal["geodesic", "chordal"] = eqx.field(static=True, default="geodesic")
    loss: LossKind = eqx.field(static=True, default="geman_mcclure")
    loss_scale: float | None = None
    l1_iterations: int = eqx.field(static=True, default=50)
    l1_scale: float = 1e-3
    cycle_weights: bool = eqx.field(static=True, default=True)
    refit: bool = eqx.field(static=True, default=True)
    refine: bool = eqx.field(static=True, default=True)
    max_iterations: int = eqx.field(static=True, default=200)
    tol: float | None = None
    linear_solver: LinearSolver = eqx.field(static=True, default="auto")
    cg_rtol: float | None = None
    cg_max_steps: int = eqx.field(static=True, default=2000)

    def __check_init__(self):
        check_loss("AveragingOptions", self.loss)
        if self.cost not in ("geodesic", "chordal"):
            raise ValueError(
                f"AveragingOptions: unknown cost {self.cost!r}; expected 'geodesic' or 'chordal'"
            )
        if self.linear_solver not in ("auto", "direct", "cg"):
            raise ValueError(
                f"AveragingOptions: unknown linear_solver {self.linear_solver!r}; "
                "expected 'auto', 'direct' or 'cg'"
            )


class RotationAveraging(eqx.Module):
    """The result of ``average_rotations`` (leading axes added by ``jax.vmap`` go first).

    Attributes:
        R: absolute rotations, (n, 3, 3), each component's anchor at the identity.
        R_init: the initialisation (or the given ``R_init``), (n, 3, 3).
        result: a ``RESULTS`` item: ``successful``; ``nonlinear_max_steps_reached`` (no
            convergence within ``max_iterations``, or a linear solve hit its cap);
            ``disconnected`` (several components, isolated nodes included, each solved
            in its own gauge: its lowest-index node at the identity); ``invalid_start``
            (``R_init`` more than 1e-3 from rotations: the solve started from their
            projection); ``invalid_edge`` (an index out of range, a negative weight or
            a measurement far from any rotation: such edges left out); ``nonfinite``
            (NaN or Inf in a measurement or weight, left out, or in ``R_init``). Where
            several apply, the later one in this list is reported. Never ``successful``
            unless every edge was used and the graph is connected.
        iterations: refinement iterations taken.
        cost: final objective sum_k w_k rho(s_k) with the options' cost and loss (at the
            final scale).
        chordal_cost: final sum_k w_k ||R_i R_k - R_j||_F^2.
        weights: final robust weights rho'(s_k) of the edges in [0, 1] (1 for least
            squares; small for edges the loss discounts), (m,).
        outliers: edges whose final error exceeds 7 sigma, (m,) bool (with the refit:
            those it left out).
        noise: sigma, the noise level (radians per axis) estimated from the final
            residuals' median angle.
        scale: the loss scale at the end (radians).
        history: the objective after each iteration (at that iteration's scale), the
            first at the initialisation; NaN after the last, (max_iterations + 1,).
        linear_steps: CG iterations summed over the solves (0 for direct solves).
    """

    R: Array
    R_init: Array
    result: RESULTS
    iterations: Array
    cost: Array
    chordal_cost: Array
    weights: Array
    outliers: Array
    noise: Array
    scale: Array
    history: Array
    linear_steps: Array

    @property
    def success(self) -> Array:
        """``result == RESULTS.successful``."""
        return self.result == RESULTS.successful
