r"""Multiple rotation averaging: a robust initialisation, then reweighted Gauss-Newton.

Given relative rotations R_k ≈ R_i^T R_j on the edges k = (i, j) of a view graph, find
absolute rotations R_i minimising

    sum_k w_k rho(s_k),   s_k = theta_k^2 (``cost="geodesic"``) or 4 sin^2(theta_k / 2)
                          (``cost="chordal"``: 2 s_k = ||R_i R_k - R_j||_F^2),

theta_k the edge's geodesic error and rho a robust loss (``RobustLoss``). Both costs
have s_k ≈ theta_k^2, so the loss scale is in radians for either.

The default is robust: an L1 start, the Geman-McClure loss with its scale estimated
from the residuals (6 sigma), then least squares on the edges within 7 sigma. View
graphs from image matching always have outliers and their noise level is rarely known;
on a clean graph the refit is least squares.

1. Initialisation: the chordal relaxation (Martinec and Pajdla 2007), the linear least
   squares min sum_k p_k w_k ||X_i R_k - X_j||_F^2 over 3x3 matrices, one anchor per
   connected component held at the identity, X_i projected to SO(3). With a robust loss
   the prior weights p_k = exp(-(s_k / 3 median s)^2) come from cycle consistency
   (``_cycles``: CEMP scores s_k of the triangles through each edge), so that outliers
   do not spoil the start; without one p_k = 1.
2. Refinement: reweighted Gauss-Newton on the world-frame residuals (``_irls``), each
   step a weighted graph Laplacian solve, dense or by conjugate gradients.

Gauge: the lowest-index node of every connected component (of the edges of positive
weight) is held at the identity. A graph of several components is solved component by
component and reported as ``disconnected``; an isolated node is a component of its own,
left at the identity. Edges that cannot be used are left out (weight 0) and reported:
a NaN or Inf in the measurement or the weight (``nonfinite``); a node index outside
[0, num_nodes) (possible only where the indices are traced: concrete ones raise), a
negative weight, or a measurement more than 1e-3 from any rotation (``invalid_edge``).
The rest of the graph is solved all the same. Measurements closer to a rotation than
that, and ``R_init``, are replaced by the nearest rotation (Newton-Schulz steps for
the measurements, ``so3jax.project`` for ``R_init``).

References:
    Martinec and Pajdla, "Robust rotation and translation estimation in multiview
    reconstruction", CVPR 2007. Chatterjee and Govindu, "Efficient and robust
    large-scale rotation averaging", ICCV 2013; "Robust relative rotation averaging",
    TPAMI 2017. Shi and Lerman, "Message passing least squares framework and its
    application to rotation synchronization", ICML 2020. Yang et al., "Graduated
    non-convexity for robust spatial perception", RA-L 2020.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

import so3jax as so3

from .._solvers.checks import as_rotation, near_rotation
from .._solvers.results import RESULTS
from ._cycles import cemp_scores, sampled_triangles
from ._graph import component_labels
from ._inputs import prepare_inputs
from ._irls import (
    OUTLIER_SIGMAS,
    Schedule,
    chain_factor,
    loss_at,
    masked_median,
    reweighted_gauss_newton,
    squared_norm,
)
from ._linear import solve_connection, solve_laplacian, weighted_degree
from ._multigrid import build_hierarchy
from ._options import AveragingOptions, RotationAveraging
from ._residuals import chordal_cost_of_angles

# "auto" factorises densely up to this many unknowns per right-hand side (n for the
# Laplacian, 3n for the chordal relaxation): d^3 / 3 operations per solve.
DIRECT_MAX_SIZE = 300
# Damping of the Gauss-Newton steps at nodes whose robust weights have fallen below
# FLOATING of their prior weights, per unit of prior weighted degree.
DAMPING, FLOATING = 0.1, 0.25
# Relative residual of the CG solves of the Gauss-Newton steps (default options).
STEP_RTOL = 1e-3
# Third nodes tried per edge when looking for triangles.
TRIANGLE_SAMPLES = 8
# Least prior weight of an edge: exp(-x^2) underflows in float32 (to exactly 0), which
# can leave a node with no weight at all and the chordal system singular.
PRIOR_FLOOR = 1e-3


def _regauge(R: Array, labels: Array) -> Array:
    """Rotate each component so that its anchor is the identity: R_i <- R_a^T R_i (and
    the anchor exactly I)."""
    anchor = (labels == jnp.arange(labels.shape[0], dtype=labels.dtype))[:, None, None]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=R.dtype), R.shape)
    return jnp.where(anchor, eye, jnp.swapaxes(R[labels], -1, -2) @ R)


def _solver_choice(options: AveragingOptions, size: int) -> str:
    if options.linear_solver == "auto":
        return "direct" if size <= DIRECT_MAX_SIZE else "cg"
    return options.linear_solver


def _cycle_prior(edges: Array, R_rel: Array, active: Array, num_nodes: int) -> Array:
    """p_k = exp(-(s_k / 3 median s)^2) from the CEMP scores, at least PRIOR_FLOOR; 1 for
    edges without a triangle."""
    triangles = sampled_triangles(edges, num_nodes, TRIANGLE_SAMPLES)
    triangles = triangles._replace(
        valid=triangles.valid & active[:, None] & active[triangles.near] & active[triangles.far]
    )
    score, has = cemp_scores(R_rel, triangles)
    typical = masked_median(score, has)
    typical = jnp.where(jnp.isfinite(typical) & (typical > 0), typical, 1.0)
    prior = jnp.maximum(jnp.exp(-((score / (3 * typical)) ** 2)), PRIOR_FLOOR)
    return jnp.where(has, prior, 1.0).astype(R_rel.dtype)


@eqx.filter_jit
def _average(edges, R_rel, weights, R_init, hierarchy, num_nodes: int, options: AveragingOptions):
    n, dtype = num_nodes, R_rel.dtype
    single = dtype == jnp.float32
    if options.tol is not None:
        tol = options.tol
    elif options.loss is None or options.refit:
        tol = 1e-6 if single else 1e-10
    else:
        tol = 1e-5 if single else 1e-6
    cg_rtol = (1e-5 if single else 1e-10) if options.cg_rtol is None else options.cg_rtol
    # Inexact Gauss-Newton: a step solved to relative residual eta adds about eta to the
    # loop's linear convergence rate and leaves its fixed point alone.
    step_rtol = STEP_RTOL if options.cg_rtol is None else options.cg_rtol
    eye = jnp.eye(3, dtype=dtype)

    # Traced indices cannot be checked at trace time: an edge outside [0, n) would be
    # gathered clamped (or wrapped, for -1) and scattered nowhere, so it is left out.
    in_range = jnp.all((edges >= 0) & (edges < n), axis=-1)
    edges = jnp.where(in_range[:, None], edges, 0)
    finite = jnp.all(jnp.isfinite(R_rel), axis=(-1, -2)) & jnp.isfinite(weights)
    # A measurement with rounding counts as the nearest rotation (the residuals' log is
    # defined on rotations only); one far from any rotation is left out.
    rotation, R_rel = near_rotation(R_rel)
    valid = in_range & ~(weights < 0) & (rotation | ~finite)
    keep = finite & valid
    R_rel = jnp.where(keep[:, None, None], R_rel, jnp.broadcast_to(eye, R_rel.shape))
    base = jnp.where(keep, weights, 0)
    active = base > 0
    labels = component_labels(jnp.where(active[:, None], edges, 0), n)
    anchors = labels == jnp.arange(n, dtype=labels.dtype)
    degree = weighted_degree(edges, base, n)
    # Grounding at the anchors (see _linear): any positive value gives the same step.
    ground = jnp.where(anchors, 1 + degree, 0).astype(dtype)

    start_ok = start_finite = jnp.array(True)
    if R_init is None:
        prior = 1.0
        if options.loss is not None and options.cycle_weights:
            prior = _cycle_prior(edges, R_rel, active, n)
        X, init_ok, init_steps = solve_connection(
            edges, base * prior, R_rel, anchors, _solver_choice(options, 3 * n), cg_rtol,
            options.cg_max_steps,
        )  # fmt: skip
        R_start = jnp.where(anchors[:, None, None], jnp.broadcast_to(eye, X.shape), so3.project(X))
    else:
        init_ok, init_steps = jnp.array(True), jnp.array(0, jnp.int32)
        rotation, R_init = as_rotation(R_init)
        start_ok, start_finite = jnp.all(rotation), jnp.all(jnp.isfinite(R_init))
        R_start = _regauge(R_init, labels)

    method = _solver_choice(options, n)

    # Levenberg damping of the nodes whose edges the loss nearly all discounts (mostly
    # outliers): it leaves the fixed point alone, keeps them from wandering between
    # iterations, and spares the well-determined nodes, whose long-range (smooth) errors
    # damping everywhere would slow down. Only in the redescending stage: in the L1
    # stage (whose weights c / |r| are far below 1 everywhere) and the refit (least
    # squares, fixed inliers) only nodes without any weight are damped (to stay put);
    # damping more turns their convergence into a slow linear one.
    def solve(w, b, undamped):
        weighted = weighted_degree(edges, w, n)
        floating = jnp.where(undamped, weighted <= 0, weighted < FLOATING * degree)
        shift = ground + jnp.where(floating, DAMPING * degree, 0)
        return solve_laplacian(
            edges, w, shift, b, method, step_rtol, options.cg_max_steps, hierarchy
        )

    schedule = Schedule(
        cost=options.cost,
        loss=options.loss,
        scale=options.loss_scale,
        l1_iterations=options.l1_iterations,
        l1_scale=options.l1_scale,
        refit=options.refit,
        max_iterations=options.max_iterations if options.refine else 0,
        tol=tol,
    )
    state = reweighted_gauss_newton(R_start, edges, R_rel, base, labels, schedule, solve)
    R = _regauge(state.R, labels)

    # The loop's residuals and noise level are those of its last iterate (the gauge
    # leaves the residuals of the edges within a component alone).
    theta = jnp.sqrt(jnp.sum(state.r * state.r, axis=-1))
    s = squared_norm(theta, options.cost)
    loss = loss_at(schedule, state.scale)
    noise = state.noise
    converged = (state.done if options.refine else jnp.array(True)) & state.solves_ok & init_ok
    converged = converged & jnp.all(jnp.isfinite(R))
    result = RESULTS.where(converged, RESULTS.successful, RESULTS.nonlinear_max_steps_reached)
    result = RESULTS.where(jnp.sum(anchors) == 1, result, RESULTS.disconnected)
    result = RESULTS.where(start_ok, result, RESULTS.invalid_start)
    result = RESULTS.where(jnp.all(valid), result, RESULTS.invalid_edge)
    result = RESULTS.where(jnp.all(finite) & start_finite, result, RESULTS.nonfinite)
    return RotationAveraging(
        R=R,
        R_init=_regauge(R_start, labels),
        result=result,
        iterations=state.k,
        cost=jnp.sum(base * loss.rho(s)),
        chordal_cost=chordal_cost_of_angles(theta, base),
        weights=jnp.where(active, loss.weight(s) * chain_factor(theta, options.cost), 0),
        outliers=(state.stage == 2) & active & ~state.inliers
        | (state.stage != 2) & active & (theta > OUTLIER_SIGMAS * noise),
        noise=noise,
        scale=jnp.asarray(state.scale, dtype),
        history=state.history,
        linear_steps=init_steps + state.linear_steps,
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
        edges: (m, 2) integer node indices (i, j) in [0, num_nodes); a concrete index
            outside raises ``ValueError``, a traced one (under a user's ``jit`` or
            ``vmap``) leaves its edge out (``invalid_edge``). A self-loop (i, i)
            constrains nothing (its error does not depend on R_i) and only adds a
            constant to the cost; a repeated edge is one more measurement of the same
            pair (as if their weights added, for equal measurements). m = 0 is allowed:
            every node is isolated.
        R_rel: (m, 3, 3) measured relative rotations; their dtype (float32 or float64)
            is the compute dtype.
        num_nodes: n >= 1, a Python int.
        weights: (m,) non-negative edge weights (default 1); 0 leaves an edge out, as
            do a negative one (``invalid_edge``) and NaN or Inf (``nonfinite``).
        R_init: (n, 3, 3) start instead of the chordal initialisation, projected to
            rotations (``invalid_start`` if one is more than 1e-3 off).
        options: an ``AveragingOptions``.
        mesh: a 1-D ``jax.sharding.Mesh``: the edge arrays are padded with zero-weight
            edges and sharded over its devices (node arrays are replicated).

    Returns:
        A ``RotationAveraging`` record.

    Raises:
        ValueError: naming ``average_rotations``, the argument, the expected and
            the received shape or value: a wrong shape or dtype of ``edges``,
            ``R_rel``, ``weights`` or ``R_init``; an index of concrete ``edges``
            outside [0, num_nodes) (the first one given with its position);
            ``num_nodes`` < 1.

    Examples:
        >>> g = averaging.synthetic_graph(20, degree=6, noise_deg=0.0, seed=0)
        >>> sol = averaging.average_rotations(g.edges, g.R_rel, 20)
        >>> print(bool(sol.success), averaging.evaluate(sol.R, g.R_true).max_deg < 1e-3)
        True True
    """
    edges, R_rel, weights, R_init, concrete = prepare_inputs(
        edges, R_rel, num_nodes, weights, R_init
    )
    m = R_rel.shape[0]
    if mesh is not None:
        edges, R_rel, weights = _pad_and_shard(edges, R_rel, weights, mesh)
    elif m == 0:  # no measurement: one zero-weight self-loop keeps every array non-empty
        edges, R_rel, weights = _pad(edges, R_rel, weights, 1)
    hierarchy = None
    if concrete is not None and _solver_choice(options, num_nodes) == "cg":
        # The multigrid set-up needs the edges on the host; traced edges (a user's jit)
        # get the diagonal preconditioner, which converges to the same answer.
        hierarchy = _hierarchy(np.asarray(edges), num_nodes)
    solution = _average(edges, R_rel, weights, R_init, hierarchy, num_nodes, options)
    if mesh is not None or m == 0:
        keep = (lambda s: s.weights, lambda s: s.outliers)
        solution = eqx.tree_at(lambda s: (s.weights, s.outliers), solution,
                               tuple(f(solution)[:m] for f in keep))  # fmt: skip
    return solution


_HIERARCHIES: dict = {}


def _hierarchy(edges: np.ndarray, num_nodes: int):
    """The multigrid levels of a graph structure, built once per structure (the last few
    are kept)."""
    key = (num_nodes, edges.shape, hash(edges.tobytes()))
    if key not in _HIERARCHIES:
        if len(_HIERARCHIES) >= 8:
            _HIERARCHIES.pop(next(iter(_HIERARCHIES)))
        _HIERARCHIES[key] = build_hierarchy(edges, num_nodes)
    return _HIERARCHIES[key]


def _pad(edges, R_rel, weights, pad: int):
    """Append ``pad`` zero-weight self-loops at node 0 with R = I: residual 0, no
    contribution."""
    eye = jnp.broadcast_to(jnp.eye(3, dtype=R_rel.dtype), (pad, 3, 3))
    edges = jnp.concatenate([edges, jnp.zeros((pad, 2), edges.dtype)])
    R_rel = jnp.concatenate([R_rel, eye])
    weights = jnp.concatenate([weights, jnp.zeros((pad,), weights.dtype)])
    return edges, R_rel, weights


def _pad_and_shard(edges, R_rel, weights, mesh):
    """Pad the edge arrays to a multiple of the mesh size and shard them along axis 0."""
    from jax.sharding import NamedSharding, PartitionSpec

    size = mesh.devices.size
    pad = (-edges.shape[0]) % size or (size if edges.shape[0] == 0 else 0)
    if pad:
        edges, R_rel, weights = _pad(edges, R_rel, weights, pad)
    sharding = NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))
    return tuple(jax.device_put(x, sharding) for x in (edges, R_rel, weights))
