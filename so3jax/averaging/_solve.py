r"""Multiple rotation averaging: chordal initialisation, then robust IRLS on SO(3)^n.

Given relative rotations R_k ≈ R_i^T R_j on the edges k = (i, j) of a view graph, find
absolute rotations R_i minimising

    sum_k w_k rho(s_k),   s_k = theta_k^2 (``cost="geodesic"``) or 4 sin^2(theta_k / 2)
                          (``cost="chordal"``: 2 s_k = ||R_i R_k - R_j||_F^2),

theta_k the edge's geodesic error and rho a robust loss (``so3jax.fitting.RobustLoss``;
least squares without one). Both costs have s_k ≈ theta_k^2, so the loss scale is in
radians for either.

1. Initialisation: the chordal relaxation (Martinec and Pajdla 2007): the linear least
   squares min sum_k w_k ||X_i R_k - X_j||_F^2 over 3x3 matrices, one anchor per
   connected component held at the identity, then X_i projected to SO(3).
2. Refinement: iteratively reweighted Gauss-Newton on the world-frame residuals
   r_k = log(R_i R_k R_j^T) (``edge_residuals``), R_i <- exp(x_i) R_i: each iteration
   reweights w_k rho'(s_k) ds_k/d(theta_k^2), then solves the grounded Laplacian system
   (L_w + G) x = -g with the exact gradient g (Chatterjee and Govindu 2013; see
   ``_residuals`` for why the Laplacian is the Gauss-Newton matrix up to O(theta^2)).
   With a robust loss the first ``l1_iterations`` use the L1 loss (their L1 start),
   then the chosen loss. The loop is a ``lax.while_loop``: it stops when no rotation
   moves by more than ``tol`` radians in an iteration, or after ``max_iterations``.

Gauge: the lowest-index node of every connected component is held at the identity. A
graph of several components is solved component by component and reported as
``disconnected``. Edges with a non-finite measurement are left out (weight 0) and the
result is ``nonfinite``.

References:
    Martinec and Pajdla, "Robust rotation and translation estimation in multiview
    reconstruction", CVPR 2007. Carlone et al., "Initialization techniques for 3D
    SLAM", ICRA 2015. Chatterjee and Govindu, "Efficient and robust large-scale rotation
    averaging", ICCV 2013; "Robust relative rotation averaging", TPAMI 2017.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

import so3jax as so3

from .._solvers.checks import check_trailing
from .._solvers.results import RESULTS
from .._solvers.robust import LossKind, RobustLoss, check_loss
from ._graph import component_labels
from ._linear import solve_connection, solve_laplacian, weighted_degree
from ._residuals import chordal_cost, edge_residuals

LinearSolver = Literal["auto", "direct", "cg"]
# "auto" factorises densely up to this many unknowns per right-hand side (n for the
# Laplacian, 3n for the chordal relaxation): d^3 / 3 operations per solve.
DIRECT_MAX_SIZE = 1000


class AveragingOptions(eqx.Module):
    """Options of ``average_rotations`` (immutable and hashable: equal options reuse the
    compiled solver).

    Attributes:
        cost: ``"geodesic"`` (sum of squared angles) or ``"chordal"`` (the Frobenius
            form, which gtsam's Shonan averaging certifies).
        loss: robust loss of each edge: ``None`` (least squares), ``"huber"``,
            ``"cauchy"``, ``"geman_mcclure"``, ``"l1"`` or ``"l_half"``.
        loss_scale: its scale c in radians.
        l1_iterations: with a loss, iterations of the L1 loss first (0: none).
        l1_scale: the L1 loss's smoothing scale, radians (pseudo-Huber below it).
        refine: run the refinement (False: the chordal initialisation only).
        max_iterations: reweighted Gauss-Newton iterations at most.
        tol: stop when no rotation moves by more than this (radians) in an iteration;
            None: 1e-10 in float64, 1e-5 in float32.
        linear_solver: ``"direct"`` (dense Cholesky), ``"cg"`` (conjugate gradients,
            matrix-free) or ``"auto"`` (direct up to 1000 unknowns: 1000 nodes for the
            refinement, 333 for the chordal relaxation).
        cg_rtol: relative residual of each CG solve; None: 1e-10 (float64), 1e-6 (float32).
        cg_max_steps: CG iterations per solve at most.
    """

    cost: Literal["geodesic", "chordal"] = eqx.field(static=True, default="geodesic")
    loss: LossKind = eqx.field(static=True, default=None)
    loss_scale: float = float(np.deg2rad(5.0))
    l1_iterations: int = eqx.field(static=True, default=10)
    l1_scale: float = 1e-3
    refine: bool = eqx.field(static=True, default=True)
    max_iterations: int = eqx.field(static=True, default=50)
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
        R_init: the chordal initialisation (or the given ``R_init``), (n, 3, 3).
        result: a ``RESULTS`` item: ``successful``; ``nonlinear_max_steps_reached`` (no
            convergence within ``max_iterations``, or a linear solve hit its cap);
            ``disconnected`` (several components, each solved in its own gauge);
            ``nonfinite`` (non-finite measurements, left out).
        iterations: refinement iterations taken.
        cost: final objective sum_k w_k rho(s_k) with the options' cost and loss.
        chordal_cost: final sum_k w_k ||R_i R_k - R_j||_F^2.
        weights: final IRLS weights rho'(s_k) of the edges in [0, 1] (1 for least
            squares; small for edges the robust loss discounts), (m,).
        history: the objective after each iteration, the first at the
            initialisation; NaN after the last, (max_iterations + 1,).
        linear_steps: CG iterations summed over the solves (0 for direct solves).
    """

    R: Array
    R_init: Array
    result: RESULTS
    iterations: Array
    cost: Array
    chordal_cost: Array
    weights: Array
    history: Array
    linear_steps: Array

    @property
    def success(self) -> Array:
        """``result == RESULTS.successful``."""
        return self.result == RESULTS.successful


def _squared_norm(theta: Array, cost: str) -> Array:
    """s = theta^2 or 4 sin^2(theta / 2): both ≈ theta^2."""
    if cost == "geodesic":
        return theta * theta
    half = jnp.sin(theta / 2)
    return 4 * half * half


def _chain_factor(theta: Array, cost: str) -> Array:
    """ds / d(theta^2): 1, or sin(theta) / theta for the chordal s (smooth at 0)."""
    if cost == "geodesic":
        return jnp.ones_like(theta)
    return jnp.sinc(theta / jnp.pi)


def _regauge(R: Array, labels: Array) -> Array:
    """Rotate each component so that its anchor is the identity: R_i <- R_a^T R_i (and
    the anchor exactly I)."""
    anchor = (labels == jnp.arange(labels.shape[0]))[:, None, None]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=R.dtype), R.shape)
    return jnp.where(anchor, eye, jnp.swapaxes(R[labels], -1, -2) @ R)


def _solver_choice(options: AveragingOptions, size: int) -> str:
    if options.linear_solver == "auto":
        return "direct" if size <= DIRECT_MAX_SIZE else "cg"
    return options.linear_solver


@eqx.filter_jit
def _average(edges, R_rel, weights, R_init, num_nodes: int, options: AveragingOptions):
    n, dtype = num_nodes, R_rel.dtype
    single = dtype == jnp.float32
    tol = (1e-5 if single else 1e-10) if options.tol is None else options.tol
    cg_rtol = (1e-6 if single else 1e-10) if options.cg_rtol is None else options.cg_rtol
    method = _solver_choice(options, n)
    eye = jnp.eye(3, dtype=dtype)

    finite = jnp.all(jnp.isfinite(R_rel), axis=(-1, -2))
    R_rel = jnp.where(finite[:, None, None], R_rel, jnp.broadcast_to(eye, R_rel.shape))
    base = jnp.where(finite, weights, 0)
    active = base > 0
    labels = component_labels(jnp.where(active[:, None], edges, 0), n)
    anchors = labels == jnp.arange(n)
    degree = weighted_degree(edges, base, n)
    # Grounding at the anchors (see _linear): any positive value gives the same step.
    ground = jnp.where(anchors, 1 + degree, 0).astype(dtype)

    if R_init is None:
        X, init_ok, init_steps = solve_connection(
            edges, base, R_rel, anchors, _solver_choice(options, 3 * n), cg_rtol,
            options.cg_max_steps,
        )  # fmt: skip
        R_start = jnp.where(anchors[:, None, None], jnp.broadcast_to(eye, X.shape), so3.project(X))
    else:
        init_ok, init_steps = jnp.array(True), jnp.array(0, jnp.int32)
        R_start = _regauge(R_init, labels)

    loss = RobustLoss(options.loss, options.loss_scale)
    l1 = RobustLoss("l1", options.l1_scale)
    l1_iterations = options.l1_iterations if options.loss is not None else 0

    def objective(R):
        theta = so3.distance(R[edges[:, 0]] @ R_rel, R[edges[:, 1]])
        return jnp.sum(base * loss.rho(_squared_norm(theta, options.cost)))

    def irls_weights(r, k):
        theta = jnp.sqrt(jnp.sum(r * r, axis=-1))
        s = _squared_norm(theta, options.cost)
        w = jnp.where(k < l1_iterations, l1.weight(s), loss.weight(s))
        return w * _chain_factor(theta, options.cost)

    def cond(state):
        k, done = state[1], state[2]
        return (k < options.max_iterations) & ~done

    def body(state):
        R, k, _, history, solves_ok, steps = state
        r = edge_residuals(R, edges, R_rel)
        w = base * irls_weights(r, k)
        i, j = edges[:, 0], edges[:, 1]
        flow = w[:, None] * r
        g = jax.ops.segment_sum(flow, i, num_segments=n) - jax.ops.segment_sum(flow, j, n)
        x, ok, used = solve_laplacian(edges, w, ground, -g, method, cg_rtol, options.cg_max_steps)
        R = so3.lplus(R, x)
        moved = jnp.max(jnp.sqrt(jnp.sum(x * x, axis=-1)))
        # Converged: nothing moves; in the L1 stage that only ends the stage.
        done = (moved <= tol) & (k + 1 >= l1_iterations)
        history = history.at[k + 1].set(objective(R))
        return R, k + 1, done | ~jnp.isfinite(moved), history, solves_ok & ok, steps + used

    history = jnp.full(options.max_iterations + 1, jnp.nan, dtype).at[0].set(objective(R_start))
    state = (R_start, jnp.array(0, jnp.int32), jnp.array(False), history, init_ok, init_steps)
    if options.refine:
        state = jax.lax.while_loop(cond, body, state)
    R, k, done, history, solves_ok, steps = state
    R = _regauge(R, labels)

    r = edge_residuals(R, edges, R_rel)
    theta = jnp.sqrt(jnp.sum(r * r, axis=-1))
    final_w = jnp.where(active, loss.weight(_squared_norm(theta, options.cost)), 0)
    converged = (done if options.refine else jnp.array(True)) & solves_ok & jnp.all(jnp.isfinite(R))
    result = RESULTS.where(converged, RESULTS.successful, RESULTS.nonlinear_max_steps_reached)
    result = RESULTS.where(jnp.sum(anchors) == 1, result, RESULTS.disconnected)
    result = RESULTS.where(jnp.all(finite), result, RESULTS.nonfinite)
    return RotationAveraging(
        R=R,
        R_init=_regauge(R_start, labels),
        result=result,
        iterations=k,
        cost=objective(R),
        chordal_cost=chordal_cost(R, edges, R_rel, base),
        weights=final_w,
        history=history,
        linear_steps=steps,
    )


def average_rotations(
    edges: ArrayLike,
    R_rel: ArrayLike,
    num_nodes: int,
    *,
    weights: ArrayLike | None = None,
    R_init: ArrayLike | None = None,
    options: AveragingOptions = AveragingOptions(),
    mesh=None,
) -> RotationAveraging:
    r"""Absolute rotations from relative ones: chordal initialisation, then robust refinement.

    Minimises sum_k w_k rho(s_k) over R in SO(3)^n for measurements R_rel[k] ≈ R_i^T R_j
    (g2o / gtsam between factors, R_i body-to-world); see the module docstring for the
    method. For world-to-camera rotations C_i with C_ij ≈ C_j C_i^T (structure from
    motion), pass ``R_rel = C_ij^T`` and transpose the result.

    Traceable: ``jax.jit`` (with ``num_nodes`` and ``options`` static) and ``jax.vmap``
    over graphs of the same size work; an eager call compiles once per shape, dtype and
    options.

    Args:
        edges: (m, 2) integer node indices (i, j) in [0, num_nodes).
        R_rel: (m, 3, 3) measured relative rotations; their dtype (float32 or float64)
            is the compute dtype.
        num_nodes: n.
        weights: (m,) non-negative edge weights (default 1); 0 leaves an edge out.
        R_init: (n, 3, 3) start instead of the chordal initialisation.
        options: an ``AveragingOptions``.
        mesh: a 1-D ``jax.sharding.Mesh``: the edge arrays are padded with zero-weight
            edges and sharded over its devices (node arrays are replicated).

    Returns:
        A ``RotationAveraging`` record.

    Examples:
        >>> g = averaging.synthetic_graph(20, degree=6, noise_deg=0.0, seed=0)
        >>> sol = averaging.average_rotations(g.edges, g.R_rel, 20)
        >>> print(bool(sol.success), averaging.evaluate(sol.R, g.R_true).max_deg < 1e-3)
        True True
    """
    name = "average_rotations"
    R_rel = jnp.asarray(R_rel)
    check_trailing(name, "R_rel", R_rel, (3, 3))
    if R_rel.ndim != 3:
        raise ValueError(f"{name}: expected R_rel of shape (m, 3, 3), got shape {R_rel.shape}")
    if jnp.issubdtype(R_rel.dtype, jnp.complexfloating):
        raise ValueError(f"{name}: expected real R_rel, got {R_rel.dtype}")
    if not jnp.issubdtype(R_rel.dtype, jnp.floating) or R_rel.dtype.itemsize < 4:
        R_rel = R_rel.astype(jnp.float32 if R_rel.dtype.itemsize < 4 else float)
    dtype, m = R_rel.dtype, R_rel.shape[0]
    edges = jnp.asarray(edges)
    if edges.shape != (m, 2) or not jnp.issubdtype(edges.dtype, jnp.integer):
        raise ValueError(
            f"{name}: expected integer edges of shape ({m}, 2), got {edges.dtype} {edges.shape}"
        )
    try:  # a range check where the indices are known (not under a user's jit)
        concrete = np.asarray(edges)
    except jax.errors.TracerArrayConversionError:
        concrete = None
    if concrete is not None and m:
        low, high = int(concrete.min()), int(concrete.max())
        if low < 0 or high >= num_nodes:
            raise ValueError(
                f"{name}: edge indices must be in [0, num_nodes) = [0, {num_nodes}), "
                f"got indices from {low} to {high}"
            )
    if weights is None:
        weights = jnp.ones(m, dtype)
    weights = jnp.asarray(weights)
    if weights.shape != (m,):
        raise ValueError(f"{name}: expected weights of shape ({m},), got shape {weights.shape}")
    weights = weights.astype(dtype)
    if R_init is not None:
        R_init = jnp.asarray(R_init)
        if R_init.shape != (num_nodes, 3, 3):
            raise ValueError(
                f"{name}: expected R_init of shape ({num_nodes}, 3, 3), got shape {R_init.shape}"
            )
        R_init = R_init.astype(dtype)
    if mesh is not None:
        edges, R_rel, weights = _pad_and_shard(edges, R_rel, weights, mesh)
    solution = _average(edges, R_rel, weights, R_init, num_nodes, options)
    if mesh is not None:
        solution = eqx.tree_at(lambda s: s.weights, solution, solution.weights[:m])
    return solution


def _pad_and_shard(edges, R_rel, weights, mesh):
    """Pad the edge arrays to a multiple of the mesh size and shard them along axis 0."""
    from jax.sharding import NamedSharding, PartitionSpec

    size = mesh.devices.size
    pad = (-edges.shape[0]) % size
    if pad:
        # Zero-weight self-loops at node 0 with R = I: residual 0, no contribution.
        eye = jnp.broadcast_to(jnp.eye(3, dtype=R_rel.dtype), (pad, 3, 3))
        edges = jnp.concatenate([edges, jnp.zeros((pad, 2), edges.dtype)])
        R_rel = jnp.concatenate([R_rel, eye])
        weights = jnp.concatenate([weights, jnp.zeros((pad,), weights.dtype)])
    sharding = NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))
    return tuple(jax.device_put(x, sharding) for x in (edges, R_rel, weights))
