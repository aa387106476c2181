"""so3jax.averaging against independent oracles.

Oracles: scipy ``Rotation`` for the residuals, plain JAX autodiff of the costs for the
stationarity of the solution, noise-free graphs with known rotations, NumPy-written
quaternion and Euler conversions for the loaders, gtsam's own parser and data.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import so3jax as so3
from so3jax import averaging

from helpers import random_rotations

# Graphs of the same size share their compiled solver; m = 117 edges is not a multiple
# of 4, so the sharded solve pads.
N, DEGREE = 30, 7.8

pytestmark = pytest.mark.usefixtures("standard_promotion")


def _gauge_free_error(R, R_true) -> np.ndarray:
    """Angles (rad) between R_i and R_true_0^T R_true_i (the gauge R_0 = I), via scipy."""
    target = np.swapaxes(R_true[0], -1, -2) @ R_true
    rel = np.swapaxes(np.asarray(R, np.float64), -1, -2) @ target
    return Rotation.from_matrix(rel.reshape(-1, 3, 3)).magnitude().reshape(rel.shape[:-2])


@pytest.mark.parametrize("size", [1, 2, 3, 10, 1001])
def test_masked_median_equals_numpy(dtype, size):
    """The bisection median of the noise estimate against np.median: odd and even
    counts, ties, constant values, everything masked (NaN)."""
    from so3jax.averaging._irls import masked_median

    median = jax.jit(masked_median)  # one compilation per shape, not one per operation
    rng = np.random.default_rng(size)
    for trial in range(4):
        values = rng.gamma(2.0, size=size)
        values = {1: np.round(values, 1), 2: np.full(size, 0.3)}.get(trial, values)
        mask = rng.uniform(size=size) < (0.7 if trial < 3 else 0.0)
        values = values.astype(dtype)
        got = float(median(jnp.asarray(values), jnp.asarray(mask)))
        if not mask.any():
            assert np.isnan(got)
            continue
        want = np.median(values[mask].astype(np.float64))
        assert abs(got - want) <= 2 * np.finfo(dtype).eps * want, (trial, got, want)
        # NaN values are left out, as by np.nanmedian.
        padded = np.append(values, np.array(np.nan, dtype))
        got_nan = float(median(jnp.asarray(padded), jnp.asarray(np.append(mask, True))))
        assert got_nan == got


# ---------------------------------------------------------------------------
# Residuals and their Jacobians
# ---------------------------------------------------------------------------


def _edge_case_graph(dtype):
    """Two nodes per edge, with errors E = I, 1e-9 rad, pi - 1e-4 and random ones."""
    targets = [np.eye(3), Rotation.from_rotvec([1e-9, 0, 0]).as_matrix()]
    targets += [Rotation.from_rotvec([0, 0, np.pi - 1e-4]).as_matrix()]
    targets += list(random_rotations(5, seed=12))
    E = np.stack(targets)
    m = len(E)
    R = random_rotations(2 * m, seed=11)
    edges = np.arange(2 * m).reshape(m, 2)
    # R_i R_k R_j^T = E_k  =>  R_k = R_i^T E_k R_j.
    R_rel = np.swapaxes(R[0::2], -1, -2) @ E @ R[1::2]
    return [jnp.asarray(x, dtype) for x in (R, R_rel)], jnp.asarray(edges), E


def test_residual_values_against_scipy():
    (R, R_rel), edges, E = _edge_case_graph(np.float64)
    r = np.asarray(averaging.edge_residuals(R, edges, R_rel))
    np.testing.assert_allclose(r, Rotation.from_matrix(E).as_rotvec(), atol=1e-12)
    theta = np.asarray(averaging.edge_angles(R, edges, R_rel))
    np.testing.assert_allclose(theta, Rotation.from_matrix(E).magnitude(), atol=1e-12)
    frob = np.sum((np.asarray(R[0::2] @ R_rel) - np.asarray(R[1::2])) ** 2)
    cost = float(averaging.chordal_cost(R, edges, R_rel, jnp.ones(len(E))))
    np.testing.assert_allclose(cost, frob, rtol=1e-12)


@pytest.mark.parametrize("mode", ["jacfwd", "jacrev"])
def test_residual_jacobians_are_the_inverse_lie_jacobians(dtype, mode):
    """d r_k / d a_i = J_l^-1(r_k), d r_k / d b_j = -J_r^-1(r_k) under R <- exp(a) R."""
    (R, R_rel), edges, _ = _edge_case_graph(dtype)
    n = R.shape[0]

    def residual(delta):
        return averaging.edge_residuals(so3.lplus(R, delta), edges, R_rel)

    J = getattr(jax, mode)(residual)(jnp.zeros((n, 3), dtype))  # (m, 3, n, 3)
    r = averaging.edge_residuals(R, edges, R_rel)
    m = r.shape[0]
    J_i = J[jnp.arange(m), :, edges[:, 0], :]
    J_j = J[jnp.arange(m), :, edges[:, 1], :]
    tol = 1e-10 if dtype == np.float64 else 2e-5
    # Row 2 is a rotation by pi - 1e-4, where the inverse Jacobians grow like 1 / (pi - t)
    # and float32 loses digits in autodiff.
    atol = np.where(np.arange(m) == 2, 1e3 * tol, tol)[:, None, None]
    np.testing.assert_array_less(
        np.abs(np.asarray(J_i - so3.left_jacobian_inverse(r))), atol + 0 * np.asarray(J_i)
    )
    np.testing.assert_array_less(
        np.abs(np.asarray(J_j + so3.right_jacobian_inverse(r))), atol + 0 * np.asarray(J_j)
    )


# ---------------------------------------------------------------------------
# Solver
# ---------------------------------------------------------------------------


def test_noise_free_graph_recovered_by_chordal_init(dtype):
    data = averaging.synthetic_graph(N, degree=DEGREE, noise_deg=0.0, seed=4)
    options = averaging.AveragingOptions(refine=False)
    sol = averaging.average_rotations(data.edges, data.R_rel.astype(dtype), N, options=options)
    assert sol.R.dtype == dtype and sol.R.shape == (N, 3, 3)
    assert bool(sol.success)
    err = _gauge_free_error(sol.R, data.R_true)
    assert err.max() < (1e-10 if dtype == np.float64 else 2e-5), err.max()
    np.testing.assert_array_equal(np.asarray(sol.R[0]), np.eye(3))  # the gauge


def _cost_gradient(R, edges, R_rel, cost):
    """Gradient of the cost in right-perturbation coordinates, by plain JAX autodiff."""
    i, j = edges[:, 0], edges[:, 1]

    def f(d):
        Rd = R @ so3.exp(d)
        if cost == "geodesic":
            return jnp.sum(so3.log(jnp.swapaxes(Rd[i] @ R_rel, -1, -2) @ Rd[j]) ** 2)
        return jnp.sum((Rd[i] @ R_rel - Rd[j]) ** 2)  # the Frobenius form

    return jax.jit(jax.grad(f))(jnp.zeros((R.shape[0], 3), R.dtype))


@pytest.mark.parametrize("cost", ["geodesic", "chordal"])
@pytest.mark.parametrize("linear_solver", ["direct", "cg"])
def test_refinement_is_a_stationary_point(cost, linear_solver):
    data = averaging.synthetic_graph(N, degree=DEGREE, noise_deg=3.0, seed=5)
    edges, R_rel = jnp.asarray(data.edges), jnp.asarray(data.R_rel)
    options = averaging.AveragingOptions(cost=cost, loss=None, linear_solver=linear_solver)
    sol = averaging.average_rotations(edges, R_rel, N, options=options)
    assert bool(sol.success)
    g_init = np.linalg.norm(_cost_gradient(sol.R_init, edges, R_rel, cost)[1:])
    g = np.linalg.norm(_cost_gradient(sol.R, edges, R_rel, cost)[1:])  # node 0 is fixed
    assert g < 1e-8 * max(g_init, 1.0), (g, g_init)
    history = np.asarray(sol.history)
    assert history[int(sol.iterations)] <= history[0]
    assert np.rad2deg(np.median(_gauge_free_error(sol.R, data.R_true))) < 4.0


@pytest.mark.parametrize("refit", [True, False])
def test_direct_and_iterative_solves_agree(refit):
    data = averaging.synthetic_graph(N, degree=DEGREE, noise_deg=3.0, outlier_fraction=0.1, seed=6)
    sols = [
        averaging.average_rotations(
            data.edges, data.R_rel, N,
            options=averaging.AveragingOptions(
                linear_solver=method, refit=refit, tol=1e-12, cg_rtol=1e-12
            ),
        )
        for method in ("direct", "cg")
    ]  # fmt: skip
    np.testing.assert_allclose(np.asarray(sols[0].R), np.asarray(sols[1].R), atol=1e-9)
    np.testing.assert_allclose(np.asarray(sols[0].R_init), np.asarray(sols[1].R_init), atol=1e-9)
    assert int(sols[0].linear_steps) == 0 < int(sols[1].linear_steps)


def test_float32_solve_keeps_dtype():
    data = averaging.synthetic_graph(N, degree=DEGREE, noise_deg=2.0, seed=6)
    sol = averaging.average_rotations(data.edges, data.R_rel.astype(np.float32), N)
    assert sol.R.dtype == np.float32 and sol.cost.dtype == np.float32
    assert bool(sol.success)
    assert np.rad2deg(np.median(_gauge_free_error(sol.R, data.R_true))) < 3.0


@pytest.mark.parametrize("fraction", [0.0, 0.1, 0.3])
def test_default_call_is_robust(fraction):
    """The default call on a well-connected graph with Haar outliers: as accurate as least
    squares on the inlier edges alone (the oracle), and the outliers flagged."""
    n = 60
    data = averaging.synthetic_graph(
        n, degree=16, noise_deg=2.0, outlier_fraction=fraction, seed=int(10 * fraction) + 1
    )
    assert abs(data.outlier.mean() - fraction) < 0.01
    sol = averaging.average_rotations(data.edges, data.R_rel, n)
    assert bool(sol.success)
    oracle = averaging.average_rotations(
        data.edges, data.R_rel, n, weights=(~data.outlier).astype(float),
        options=averaging.AveragingOptions(loss=None),
    )  # fmt: skip
    err = np.rad2deg(_gauge_free_error(sol.R, data.R_true))
    err_oracle = np.rad2deg(_gauge_free_error(oracle.R, data.R_true))
    assert np.median(err) < 1.05 * np.median(err_oracle) + 1e-9, (err, err_oracle)
    assert err.max() < 1.5 * err_oracle.max() + 1e-9
    flagged = np.asarray(sol.outliers)
    if fraction:
        precision = data.outlier[flagged].mean()
        recall = flagged[data.outlier].mean()
        assert precision > 0.9 and recall > 0.9, (precision, recall)
        least_squares = averaging.average_rotations(
            data.edges, data.R_rel, n, options=averaging.AveragingOptions(loss=None)
        )
        err_ls = np.rad2deg(_gauge_free_error(least_squares.R, data.R_true))
        assert np.mean(err_ls) > 1.5 * np.mean(err), (err_ls, err)
    else:
        assert not flagged.any()
    # The answer is the least-squares solution on the edges it keeps.
    kept = (~flagged).astype(float)
    i, j = jnp.asarray(data.edges[:, 0]), jnp.asarray(data.edges[:, 1])

    def cost(d):
        Rd = sol.R @ so3.exp(d)
        r = so3.log(jnp.swapaxes(Rd[i] @ data.R_rel, -1, -2) @ Rd[j])
        return jnp.sum(kept * jnp.sum(r * r, axis=-1))

    grad = jax.grad(cost)(jnp.zeros((n, 3)))
    assert np.linalg.norm(grad[1:]) < 1e-7


def test_least_squares_is_far_off_with_outliers_on_a_local_graph():
    """A random geometric graph (local, many hops across) with 20% outliers: the robust
    default gets near the oracle where least squares does not."""
    data = averaging.random_geometric_graph(
        300, degree=10, noise_deg=5.0, outlier_fraction=0.2, seed=3
    )
    n = data.R_true.shape[0]
    sol = averaging.average_rotations(data.edges, data.R_rel, n)
    ls = averaging.average_rotations(data.edges, data.R_rel, n,
                                     options=averaging.AveragingOptions(loss=None))  # fmt: skip
    oracle = averaging.average_rotations(
        data.edges, data.R_rel, n, weights=(~data.outlier).astype(float),
        options=averaging.AveragingOptions(loss=None),
    )  # fmt: skip
    mean = [averaging.evaluate(s.R, data.R_true).mean_deg for s in (sol, ls, oracle)]
    assert mean[0] < 1.2 * mean[2] and mean[1] > 2 * mean[2], mean


def test_jit_and_vmap_over_graphs_equal_single_calls():
    """Traced indices out of range (N, -1, 2^33, which a cast to int32 would wrap to 0)
    cannot raise: their edges are left out and reported, the rest solved as without them."""
    graphs = [averaging.synthetic_graph(N, degree=DEGREE, noise_deg=3.0, seed=s) for s in (1, 2, 3)]
    options = averaging.AveragingOptions()
    single = [averaging.average_rotations(g.edges, g.R_rel, N, options=options) for g in graphs]
    edges = [g.edges.copy() for g in graphs] + [graphs[0].edges.copy(), graphs[1].edges.copy()]
    # Not chain edges (synthetic_graph starts with a chain): the graphs stay connected.
    edges[3][N + 3, 1], edges[4][N + 5, 0] = N, -1
    R_rel = jnp.stack([jnp.asarray(g.R_rel) for g in graphs + graphs[:2]])
    dropped = []
    for g, k in ((graphs[0], N + 3), (graphs[1], N + 5), (graphs[2], N + 4)):
        weights = np.ones(len(g.edges))
        weights[k] = 0.0
        dropped.append(averaging.average_rotations(g.edges, g.R_rel, N, weights=weights))

    def solve(edges, R_rel):
        return averaging.average_rotations(edges, R_rel, N, options=options)

    batched = jax.jit(jax.vmap(solve))(jnp.asarray(np.stack(edges)), R_rel)
    jitted = jax.jit(solve)(jnp.asarray(edges[1]), R_rel[1])
    for k, sol in enumerate(single + dropped[:2]):
        np.testing.assert_allclose(np.asarray(batched.R[k]), np.asarray(sol.R), atol=1e-9)
        assert int(batched.iterations[k]) == int(sol.iterations)
    np.testing.assert_allclose(np.asarray(jitted.R), np.asarray(single[1].R), atol=1e-9)
    invalid = np.asarray(batched.result == averaging.RESULTS.invalid_edge)
    assert invalid.tolist() == [False] * 3 + [True] * 2
    assert np.asarray(batched.success).tolist() == [True] * 3 + [False] * 2
    wrapping = graphs[2].edges.astype(np.int64)
    wrapping[N + 4, 1] = 2**33
    sol = jax.jit(solve)(jnp.asarray(wrapping), R_rel[2])
    assert sol.result == averaging.RESULTS.invalid_edge
    np.testing.assert_allclose(np.asarray(sol.R), np.asarray(dropped[2].R), atol=1e-9)


def test_repeated_eager_calls_compile_nothing():
    from jax import monitoring

    compiles = []

    def listener(event: str, duration_secs: float, **kwargs: str | int) -> None:
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(event)

    monitoring.register_event_duration_secs_listener(listener)
    n = 23  # a size no other test uses: the first call compiles
    try:
        data = averaging.synthetic_graph(n, degree=DEGREE, noise_deg=3.0, seed=8)
        options = averaging.AveragingOptions()
        jax.block_until_ready(
            averaging.average_rotations(data.edges, data.R_rel, n, options=options)
        )
        before = len(compiles)
        jax.block_until_ready(
            averaging.average_rotations(data.edges, data.R_rel, n, options=options)
        )
        second = len(compiles) - before
    finally:
        monitoring.unregister_event_duration_listener(listener)
    assert before > 0 and second == 0


def test_disconnected_graph_solves_each_component_and_says_so():
    a = averaging.synthetic_graph(12, degree=4, noise_deg=0.0, seed=9)
    b = averaging.synthetic_graph(8, degree=4, noise_deg=0.0, seed=10)
    edges = np.concatenate([a.edges, b.edges + 12])
    R_rel = np.concatenate([a.R_rel, b.R_rel])
    sol = averaging.average_rotations(edges, R_rel, 21)  # node 20 is isolated
    assert sol.result == averaging.RESULTS.disconnected
    assert _gauge_free_error(sol.R[:12], a.R_true).max() < 1e-9
    assert _gauge_free_error(sol.R[12:20], b.R_true).max() < 1e-9
    np.testing.assert_array_equal(
        np.asarray(sol.R)[[0, 12, 20]], np.broadcast_to(np.eye(3), (3, 3, 3))
    )
    labels = np.asarray(averaging.component_labels(jnp.asarray(edges), 21))
    np.testing.assert_array_equal(labels, [0] * 12 + [12] * 8 + [20])


def test_nonfinite_measurements_are_left_out_and_reported():
    data = averaging.synthetic_graph(N, degree=DEGREE, noise_deg=0.0, seed=11)
    R_rel = data.R_rel.copy()
    R_rel[N + 3, 0, 0] = np.nan  # not a chain edge: the graph stays connected
    R_rel[N + 5, 1, 1] = np.inf
    sol = averaging.average_rotations(data.edges, R_rel, N)
    assert sol.result == averaging.RESULTS.nonfinite
    assert np.all(np.isfinite(np.asarray(sol.R)))
    assert _gauge_free_error(sol.R, data.R_true).max() < 1e-9
    assert np.isfinite(float(sol.cost))


def test_unusable_weights_and_measurements_are_left_out_and_reported():
    """NaN or Inf weights (``nonfinite``), a negative weight or a measurement far from any
    rotation (``invalid_edge``) leave their edge out and the rest solved; a measurement
    off by rounding is projected and used."""
    data = averaging.synthetic_graph(N, degree=DEGREE, noise_deg=0.0, seed=11)
    k = N + 3  # not a chain edge
    flip = np.diag([1.0, 1.0, -1.0])
    rounded = data.R_rel[k] + 1e-7 * np.random.default_rng(3).normal(size=(3, 3))
    cases = [
        ("weights", np.nan, averaging.RESULTS.nonfinite),
        ("weights", np.inf, averaging.RESULTS.nonfinite),
        ("weights", -1.0, averaging.RESULTS.invalid_edge),
        ("R_rel", 2 * np.eye(3), averaging.RESULTS.invalid_edge),
        ("R_rel", data.R_rel[k] @ flip, averaging.RESULTS.invalid_edge),
        ("R_rel", rounded, averaging.RESULTS.successful),
    ]
    for what, value, expected in cases:
        weights, R_rel = np.ones(len(data.edges)), data.R_rel.copy()
        (weights if what == "weights" else R_rel)[k] = value
        sol = averaging.average_rotations(data.edges, R_rel, N, weights=weights)
        assert sol.result == expected, (what, value)
        assert np.all(np.isfinite(np.asarray(sol.R))) and np.isfinite(float(sol.cost))
        error = _gauge_free_error(sol.R, data.R_true).max()
        assert error < (1e-6 if expected == averaging.RESULTS.successful else 1e-9), error
        if expected != averaging.RESULTS.successful:
            assert float(sol.weights[k]) == 0.0


def test_start_that_is_not_rotations_is_projected_and_reported():
    data = averaging.synthetic_graph(N, degree=DEGREE, noise_deg=0.0, seed=11)
    options = averaging.AveragingOptions(loss=None)
    R_true = np.swapaxes(data.R_true[0], -1, -2) @ data.R_true
    noise = 1e-7 * np.random.default_rng(4).normal(size=R_true.shape)
    nan = R_true.copy()
    nan[3, 0, 0] = np.nan
    cases = [
        (2 * R_true, averaging.RESULTS.invalid_start),
        (R_true @ np.diag([1.0, -1.0, 1.0]), None),
        (R_true + noise, averaging.RESULTS.successful),
        (nan, averaging.RESULTS.nonfinite),
    ]
    for R_init, expected in cases:
        sol = averaging.average_rotations(data.edges, data.R_rel, N, R_init=R_init, options=options)
        if expected is None:  # a reflection of every node
            assert sol.result == averaging.RESULTS.invalid_start
            continue
        assert sol.result == expected
        if expected != averaging.RESULTS.nonfinite:
            R = np.asarray(sol.R)
            np.testing.assert_allclose(
                np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-12
            )
            assert _gauge_free_error(R, data.R_true).max() < 1e-9


def test_graph_without_edges_is_isolated_nodes():
    options = averaging.AveragingOptions(loss=None, refine=False)
    sol = averaging.average_rotations(
        np.zeros((0, 2), int), np.zeros((0, 3, 3)), 3, options=options
    )
    assert sol.result == averaging.RESULTS.disconnected
    np.testing.assert_array_equal(np.asarray(sol.R), np.broadcast_to(np.eye(3), (3, 3, 3)))
    assert sol.weights.shape == sol.outliers.shape == (0,)


def test_self_loops_and_duplicate_edges_are_harmless():
    data = averaging.synthetic_graph(N, degree=DEGREE, noise_deg=0.0, seed=12)
    edges = np.concatenate([data.edges, [[3, 3]], data.edges[:5]])
    R_rel = np.concatenate([data.R_rel, random_rotations(1, seed=1), data.R_rel[:5]])
    sol = averaging.average_rotations(edges, R_rel, N)
    assert bool(sol.success)
    assert _gauge_free_error(sol.R, data.R_true).max() < 1e-9


RING = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(R_rel=np.zeros((4, 3))),
         r"expected R_rel of shape \(\.\.\., 3, 3\), got shape \(4, 3\)"),
        (dict(edges=RING[:3]), r"expected integer edges of shape \(4, 2\)"),
        (dict(edges=RING.astype(float)),
         r"expected integer edges of shape \(4, 2\), got float64"),
        (dict(edges=np.where(RING == 3, 4, RING)),
         r"edges must hold node indices in \[0, num_nodes\) = \[0, 4\), "
         r"got edges\[2, 1\] = 4 \(2 out of range\)"),
        (dict(edges=np.where(RING == 3, -1, RING)),
         r"edges must hold node indices in \[0, num_nodes\) = \[0, 4\), got edges\[2, 1\] = -1"),
        (dict(edges=np.where(RING == 3, 2**32 + 1, RING)),  # 1 after a cast to int32
         r"edges must hold node indices .*, got edges\[2, 1\] = 4294967297"),
        (dict(num_nodes=0), r"expected num_nodes >= 1, got 0"),
        (dict(num_nodes=4.0), r"expected num_nodes a Python int, got 4.0"),
        (dict(weights=np.ones(3)), r"expected weights of shape \(4,\), got shape \(3,\)"),
        (dict(R_init=np.zeros((3, 3, 3))),
         r"expected R_init of shape \(4, 3, 3\), got shape \(3, 3, 3\)"),
    ],
    ids=["R_rel", "edges shape", "edges dtype", "high", "negative", "wrapping", "no nodes",
         "float nodes", "weights", "R_init"],
)  # fmt: skip
def test_input_errors_name_function_and_argument(kwargs, message):
    args: dict[str, Any] = dict(edges=RING, R_rel=np.tile(np.eye(3), (4, 1, 1)))
    args.update(kwargs)
    edges, R_rel, num_nodes = args.pop("edges"), args.pop("R_rel"), args.pop("num_nodes", 4)
    with pytest.raises(ValueError, match="average_rotations: " + message):
        averaging.average_rotations(edges, R_rel, num_nodes, **args)


def test_unknown_options_are_clear_errors():
    with pytest.raises(ValueError, match="AveragingOptions: unknown loss 'tukey'"):
        averaging.AveragingOptions(loss="tukey")  # pyright: ignore[reportArgumentType]
    with pytest.raises(ValueError, match="AveragingOptions: unknown cost 'l2'"):
        averaging.AveragingOptions(cost="l2")  # pyright: ignore[reportArgumentType]
    with pytest.raises(ValueError, match="AveragingOptions: unknown linear_solver 'qr'"):
        averaging.AveragingOptions(linear_solver="qr")  # pyright: ignore[reportArgumentType]


def test_evaluate_aligns_with_robust_median():
    R_gt = random_rotations(40, seed=21)
    G = Rotation.from_rotvec([0.3, -1.0, 2.0]).as_matrix()
    R_est = G.T @ R_gt  # the same rotations in another gauge
    R_est[:5] = random_rotations(5, seed=22)  # five nodes badly wrong
    res = averaging.evaluate(jnp.asarray(R_est), jnp.asarray(R_gt))
    assert res.median_deg < 1e-9
    np.testing.assert_allclose(res.alignment, G, atol=1e-9)
    assert res.max_deg > 1.0


def test_sphere2500_reaches_the_chordal_optimum():
    gtsam = pytest.importorskip("gtsam")
    graph = averaging.load_pose_graph(gtsam.findExampleDataFile("sphere2500.txt"))
    truth = averaging.load_pose_graph(gtsam.findExampleDataFile("sphere2500_groundtruth.txt"))
    R_gt = averaging.chain_rotations(truth.edges, truth.R_rel, truth.num_nodes)
    options = averaging.AveragingOptions(cost="chordal", loss=None)
    sol = averaging.average_rotations(graph.edges, graph.R_rel, graph.num_nodes, options=options)
    assert bool(sol.success)
    # Shonan averaging (certifiably optimal) returns 8.8657471103 on this graph: the
    # optimum is at or below it.
    assert float(sol.chordal_cost) <= 8.8657471103
    np.testing.assert_allclose(float(sol.chordal_cost), 8.8657157718, rtol=1e-8)
    ev = averaging.evaluate(sol.R, R_gt)
    assert ev.mean_deg < 1.77 and ev.median_deg < 1.58
    # The robust default on this outlier-free graph: least squares within noise.
    robust = averaging.average_rotations(graph.edges, graph.R_rel, graph.num_nodes)
    assert bool(robust.success)
    ev = averaging.evaluate(robust.R, R_gt)
    assert ev.mean_deg < 1.77 and ev.median_deg < 1.58, ev


# ---------------------------------------------------------------------------
# Loaders
# ---------------------------------------------------------------------------

G2O = """\
# a tiny pose graph
VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1
VERTEX_SE3:QUAT 1 1 0 0 0.1 0.2 0.3 0.927362
VERTEX_SE3:QUAT 5 2 0 0 -0.5 0.5 0.5 0.5

EDGE_SE3:QUAT 0 1 1 0 0 0.1 0.2 0.3 0.927362 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1
EDGE_SE3:QUAT 1 5 1 0 0 0 0 0.7071068 0.7071068 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1
FIX 0
"""


def test_load_g2o(tmp_path):
    path = tmp_path / "tiny.g2o"
    path.write_text(G2O)
    g = averaging.load_pose_graph(path)
    assert g.num_nodes == 3
    np.testing.assert_array_equal(g.node_ids, [0, 1, 5])
    np.testing.assert_array_equal(g.edges, [[0, 1], [1, 2]])
    expected = Rotation.from_quat([[0.1, 0.2, 0.3, 0.927362], [0, 0, 0.7071068, 0.7071068]])
    np.testing.assert_allclose(g.R_rel, expected.as_matrix(), atol=1e-6)
    np.testing.assert_allclose(g.t_rel, [[1, 0, 0], [1, 0, 0]])
    assert g.R_nodes is not None
    np.testing.assert_allclose(
        g.R_nodes[2], Rotation.from_quat([-0.5, 0.5, 0.5, 0.5]).as_matrix(), atol=1e-12
    )


def test_load_edge3_convention(tmp_path):
    angles = np.random.default_rng(8).uniform(-3, 3, size=(4, 3))  # roll, pitch, yaw
    lines = [
        f"EDGE3 {k} {k + 1} 0.1 0.2 0.3 {r} {p} {y}" + " 1" * 21
        for k, (r, p, y) in enumerate(angles)
    ]
    path = tmp_path / "edges.txt"
    path.write_text("\n".join(lines) + "\n")
    g = averaging.load_pose_graph(path)
    # Rz(yaw) Ry(pitch) Rx(roll): scipy's intrinsic "ZYX" with (yaw, pitch, roll).
    expected = Rotation.from_euler("ZYX", angles[:, ::-1]).as_matrix()
    np.testing.assert_allclose(g.R_rel, expected, atol=1e-12)
    assert g.R_nodes is None and g.num_nodes == 5


@pytest.mark.parametrize(
    "bad, message",
    [
        ("EDGE3 0 1 0.1 0.2 0.3 0.1 0.2\n",
         r":3: EDGE3 needs 8 fields \(i j x y z roll pitch yaw\), got 7"),
        ("EDGE_SE3:QUAT 0 1 1 0 0 0 0 x 1\n",
         r":3: EDGE_SE3:QUAT field 8 \(qz\) is not a number: 'x'"),
        ("EDGE_SE2 0 1 1 0 0\n", r":3: unknown tag 'EDGE_SE2'"),
        ("EDGE3 0 1.5 0 0 0 0 0 0\n", r":3: EDGE3 field 2 \(j\) is not an integer node id: '1.5'"),
        ("EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 0\n",
         r":3: EDGE_SE3:QUAT fields 6 to 9 \(qx qy qz qw\) are a quaternion of norm 0,"),
        ("VERTEX_SE3:QUAT 2 0 0 0 0 0 0 1e-200\n",
         r":3: VERTEX_SE3:QUAT fields 5 to 8 \(qx qy qz qw\) are a quaternion of norm 1e-200"),
        ("EDGE3 0 99999999999999999999 0 0 0 0 0 0\n",
         r":3: EDGE3 field 2 \(j\) is a node id outside \[0, 2\^62\): 99999999999999999999"),
        ("EDGE3 -1 1 0 0 0 0 0 0\n", r":3: EDGE3 field 1 \(i\) is a node id outside"),
        ("EDGE3 0 1 0 0 0 nan 0 0\n", r":3: EDGE3 field 6 \(roll\) is not finite: 'nan'"),
        ("VERTEX_SE3:QUAT 2 0 0 0 0 0 0 inf\n", r":3: VERTEX_SE3:QUAT field 8 \(qw\) is not"),
    ],
    ids=["short", "not a number", "tag", "id", "zero quat", "tiny quat", "huge id", "negative id",
         "nan", "inf"],
)  # fmt: skip
def test_loader_errors_name_the_line(tmp_path, bad, message):
    path = tmp_path / "bad.txt"
    path.write_text("EDGE3 0 1 0 0 0 0 0 0\n# comment\n" + bad)
    with pytest.raises(ValueError, match=message):
        averaging.load_pose_graph(path)


def test_loader_rejects_invalid_utf8_and_files_without_edges(tmp_path):
    path = tmp_path / "binary.g2o"
    path.write_bytes(b"EDGE3 0 1 0 0 0 0 0 0\nEDGE3 0 2 \xff\xfe\n")
    with pytest.raises(ValueError, match=r"binary.g2o:2: not UTF-8 text \(.* at byte 11 of"):
        averaging.load_pose_graph(path)
    path = tmp_path / "empty.g2o"
    path.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="no edges"):
        averaging.load_pose_graph(path)


def test_chain_rotations_recovers_truth():
    data = averaging.synthetic_graph(15, degree=4, noise_deg=0.0, seed=9)
    R = averaging.chain_rotations(data.edges, data.R_rel, 15)
    assert _gauge_free_error(R, data.R_true).max() < 1e-12


def test_sphere2500_ground_truth_convention():
    gtsam = pytest.importorskip("gtsam")
    path = gtsam.findExampleDataFile("sphere2500_groundtruth.txt")
    g = averaging.load_pose_graph(path)
    assert g.num_nodes == 2500 and len(g.edges) == 4949
    # Our reading of the angles agrees with gtsam's own parser.
    theirs = np.stack([f.measured().rotation().matrix() for f in gtsam.parse3DFactors(path)])
    np.testing.assert_allclose(g.R_rel, theirs, atol=1e-12)
    # Chained from node 0 along a spanning tree, the ground truth satisfies every
    # edge, loop closures included (the file has 6 significant digits).
    R = averaging.chain_rotations(g.edges, g.R_rel, g.num_nodes)
    angles = np.asarray(
        averaging.edge_angles(jnp.asarray(R), jnp.asarray(g.edges), jnp.asarray(g.R_rel))
    )
    assert np.rad2deg(angles.max()) < 1e-3
    # The other common reading (roll, pitch, yaw about x, y, z, extrinsic) breaks them.
    raw = np.loadtxt(path, usecols=range(1, 9))
    wrong = Rotation.from_euler("xyz", raw[:, 5:8][:, ::-1]).as_matrix()
    R_w = averaging.chain_rotations(g.edges, wrong, g.num_nodes)
    angles_w = averaging.edge_angles(jnp.asarray(R_w), jnp.asarray(g.edges), jnp.asarray(wrong))
    assert np.rad2deg(np.asarray(angles_w).max()) > 1.0


# ---------------------------------------------------------------------------
# Sharding
# ---------------------------------------------------------------------------

SHARDED = textwrap.dedent(
    """
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from jax.sharding import Mesh
    from so3jax import averaging
    assert len(jax.devices()) == 4, jax.devices()
    data = np.load({data!r})
    mesh = Mesh(np.array(jax.devices()), ("edges",))
    options = averaging.AveragingOptions(**{kw!r})
    sol = averaging.average_rotations(data["edges"], data["R_rel"], {n}, options=options, mesh=mesh)
    np.savez({out!r}, R=np.asarray(sol.R), cost=float(sol.cost), iterations=int(sol.iterations),
             devices=len(sol.R.sharding.device_set), weights=np.asarray(sol.weights))
    """
)


def test_sharded_solve_matches_single_device(tmp_path):
    data = averaging.synthetic_graph(N, degree=DEGREE, noise_deg=3.0, outlier_fraction=0.1, seed=10)
    assert len(data.edges) % 4 != 0  # the sharded solve pads the edge arrays
    kw: dict[str, Any] = dict(
        loss="cauchy", l1_iterations=0, max_iterations=3, tol=0.0, linear_solver="cg"
    )
    sol = averaging.average_rotations(
        data.edges, data.R_rel, N, options=averaging.AveragingOptions(**kw)
    )
    np.savez(tmp_path / "graph.npz", edges=data.edges, R_rel=data.R_rel)
    code = SHARDED.format(
        data=str(tmp_path / "graph.npz"), out=str(tmp_path / "sharded.npz"), n=N, kw=kw
    )
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    ).strip()
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-3000:]
    sharded = np.load(tmp_path / "sharded.npz")
    assert int(sharded["iterations"]) == int(sol.iterations) == 3
    assert sharded["weights"].shape == (len(data.edges),)
    np.testing.assert_allclose(sharded["R"], np.asarray(sol.R), atol=1e-9)
    # The cost is at the estimated loss scale, whose sums run in another order.
    assert abs(float(sharded["cost"]) - float(sol.cost)) <= 1e-8 * float(sol.cost)


# ---------------------------------------------------------------------------
# Cycle consistency, multigrid, generators
# ---------------------------------------------------------------------------


def test_sampled_triangles_are_triangles_and_cover_the_brute_force_ones():
    from so3jax.averaging._cycles import cycle_angles, sampled_triangles

    g = averaging.random_geometric_graph(150, degree=8, noise_deg=0.0, seed=4)
    n, edges = g.R_true.shape[0], g.edges
    tri = sampled_triangles(jnp.asarray(edges), n, samples=64)  # all neighbours
    near, far, valid = (np.asarray(a) for a in (tri.near, tri.far, tri.valid))
    found = set()
    for k, s in zip(*np.nonzero(valid), strict=True):
        nodes = set(edges[k]) | set(edges[near[k, s]]) | set(edges[far[k, s]])
        assert len(nodes) == 3  # three edges on three nodes
        found.add((k, frozenset(nodes)))
    # Brute force: every triangle through every edge.
    adjacency = [set() for _ in range(n)]
    for a, b in edges:
        adjacency[a].add(b)
        adjacency[b].add(a)
    expected = {
        (k, frozenset((a, b, c)))
        for k, (a, b) in enumerate(edges)
        for c in adjacency[a] & adjacency[b]
    }
    assert found == expected
    # Noise-free measurements close every cycle.
    d = np.asarray(cycle_angles(jnp.asarray(g.R_rel), tri))
    assert d[valid].max() < 1e-6


def test_cycle_scores_separate_outliers():
    from so3jax.averaging._cycles import cemp_scores, sampled_triangles

    g = averaging.random_geometric_graph(
        1000, degree=10, noise_deg=5.0, outlier_fraction=0.2, seed=5
    )
    n = g.R_true.shape[0]
    score, has = cemp_scores(jnp.asarray(g.R_rel), sampled_triangles(jnp.asarray(g.edges), n, 8))
    score, has = np.asarray(score), np.asarray(has)
    inl, out = score[has & ~g.outlier], score[has & g.outlier]
    # Rank statistic: the share of (outlier, inlier) pairs the scores order right.
    ranks = np.concatenate([out, inl]).argsort().argsort()
    auc = (ranks[: len(out)].sum() - len(out) * (len(out) - 1) / 2) / (len(out) * len(inl))
    assert auc > 0.93, auc
    assert has.mean() > 0.95


def test_multigrid_preconditioned_cg_matches_the_direct_solve():
    from so3jax.averaging._linear import solve_laplacian
    from so3jax.averaging._multigrid import build_hierarchy, v_cycle

    g = averaging.random_geometric_graph(2000, degree=10, noise_deg=0.0, seed=6)
    n, edges = g.R_true.shape[0], jnp.asarray(g.edges)
    hierarchy = build_hierarchy(g.edges, n)
    assert len(hierarchy) >= 1 and hierarchy[-1].coarse_nodes <= 200
    for level, size in zip(hierarchy, [n] + [lv.coarse_nodes for lv in hierarchy], strict=False):
        aggregate = np.asarray(level.aggregate)
        assert aggregate.shape == (size,) and set(aggregate) == set(range(level.coarse_nodes))
    rng = np.random.default_rng(0)
    w = jnp.asarray(10.0 ** rng.uniform(-4, 0, len(g.edges)))  # weights spanning 4 decades
    ground = jnp.zeros(n).at[0].set(1.0)
    b = jnp.asarray(rng.normal(size=(n, 3)))
    b = b - jnp.mean(b, axis=0, keepdims=True)  # consistent: b sums to zero
    direct, _, _ = solve_laplacian(edges, w, ground, b, "direct", 0.0, 0)
    x, ok, steps = solve_laplacian(edges, w, ground, b, "cg", 1e-12, 500, hierarchy)
    plain, ok_plain, steps_plain = solve_laplacian(edges, w, ground, b, "cg", 1e-12, 5000)
    assert bool(ok) and int(steps) < int(steps_plain) / 3
    np.testing.assert_allclose(
        np.asarray(x), np.asarray(direct), atol=1e-8 * float(jnp.abs(direct).max())
    )
    # The V-cycle is symmetric positive definite (as CG needs).
    M = v_cycle(edges, w, ground, hierarchy)
    u, v = (jnp.asarray(rng.normal(size=(n, 1))) for _ in range(2))
    np.testing.assert_allclose(float(jnp.sum(u * M(v))), float(jnp.sum(v * M(u))), rtol=1e-10)
    assert float(jnp.sum(u * M(u))) > 0


def test_conjugate_gradients_take_long_steps_in_float32():
    """Step lengths far beyond 1 / (n eps) (an SPD preconditioner scaled down 1e4 times) are
    no breakdown: the float32 CG reaches the float64 direct solution."""
    from so3jax.averaging._linear import (
        conjugate_gradients,
        laplacian_apply,
        laplacian_dense,
        solve_laplacian,
    )

    g = averaging.random_geometric_graph(3000, degree=10, noise_deg=0.0, seed=9)
    n = g.R_true.shape[0]
    rng = np.random.default_rng(1)
    w = 10.0 ** rng.uniform(-2, 0, len(g.edges))
    ground = np.zeros(n)
    ground[0] = 1.0
    b = rng.normal(size=(n, 3))
    b -= b.mean(axis=0)
    e64, w64, ground64, b64 = (jnp.asarray(x) for x in (g.edges, w, ground, b))
    direct, _, _ = solve_laplacian(e64, w64, ground64, b64, "direct", 0.0, 0)
    edges, w32, ground32, b32 = (jnp.asarray(x, np.float32) for x in (g.edges, w, ground, b))
    edges = edges.astype(jnp.int32)
    degree = np.asarray(laplacian_dense(edges, w32, ground32, n)).diagonal()
    inv = jnp.asarray(1e-4 / degree, jnp.float32)
    x, ok, steps = conjugate_gradients(
        lambda x: laplacian_apply(edges, w32, ground32, x), lambda r: r * inv[:, None],
        b32, 1e-5, 5000,
    )  # fmt: skip
    assert x.dtype == jnp.float32 and bool(ok), int(steps)
    scale = float(jnp.abs(direct).max())
    np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(direct), atol=1e-3 * scale)


def test_float32_default_call_on_a_local_graph_with_outliers():
    """float32 throughout (multigrid CG, cycle weights, refit) on a 500-node random
    geometric graph with 20% outliers: converged, and as accurate as in float64."""
    data = averaging.random_geometric_graph(500, degree=10, outlier_fraction=0.2, seed=2)
    n = data.R_true.shape[0]
    sols = [averaging.average_rotations(data.edges, data.R_rel.astype(t), n)
            for t in (np.float32, np.float64)]  # fmt: skip
    assert [bool(s.success) for s in sols] == [True, True]
    errs = [averaging.evaluate(s.R, data.R_true).mean_deg for s in sols]
    assert sols[0].R.dtype == np.float32 and abs(errs[0] - errs[1]) < 0.05 * errs[1], errs


def test_generators():
    g = averaging.random_geometric_graph(2000, degree=10, noise_deg=0.0, seed=7)
    n = g.R_true.shape[0]
    assert n > 1900 and 9 < 2 * len(g.edges) / n < 11
    assert len(np.unique(np.asarray(averaging.component_labels(jnp.asarray(g.edges), n)))) == 1
    v = averaging.synthetic_view_graph(900, degree=12, outlier_fraction=0.2, flip_share=1.0, seed=8)
    assert len(np.unique(np.asarray(averaging.component_labels(jnp.asarray(v.edges), 900)))) == 1
    # Every outlier here is a flip: the true relative rotation turned 180 deg about camera y.
    i, j = v.edges[v.outlier, 0], v.edges[v.outlier, 1]
    clean = np.swapaxes(v.R_true[i], -1, -2) @ v.R_true[j]
    flip = np.swapaxes(clean, -1, -2) @ v.R_rel[v.outlier]
    np.testing.assert_allclose(flip, np.broadcast_to(np.diag([-1.0, 1, -1]), flip.shape), atol=1e-9)
    # And the cameras look horizontally (optical axis in the xy-plane).
    assert np.abs(v.R_true[:, 2, 2]).max() < 1e-9


# ---------------------------------------------------------------------------
# What the result reports is what its rotations give
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("components", [1, 2])
def test_reported_cost_and_noise_are_those_of_the_returned_rotations(components):
    """The result's chordal cost, noise level, weights and outliers come from the loop's
    last residuals (before the per-component gauge is fixed): recomputed here from the
    returned rotations with so3.distance (another code path)."""
    from so3jax.averaging._irls import OUTLIER_SIGMAS, noise_level

    data = averaging.synthetic_graph(N, degree=DEGREE, noise_deg=3.0, outlier_fraction=0.2, seed=12)
    edges, R_rel = data.edges, data.R_rel
    if components == 2:  # a second copy of the graph, nodes N..2N-1, not linked
        edges, R_rel = np.concatenate([edges, edges + N]), np.concatenate([R_rel, R_rel])
    n = components * N
    sol = averaging.average_rotations(edges, R_rel, n)
    theta = np.asarray(averaging.edge_angles(sol.R, edges, R_rel))
    ones = np.ones(len(edges))
    expected_cost = float(averaging.chordal_cost(sol.R, edges, R_rel, jnp.asarray(ones)))
    assert abs(float(sol.chordal_cost) - expected_cost) <= 1e-12 * expected_cost
    expected_noise = float(noise_level(jnp.asarray(theta), jnp.ones(len(edges), bool)))
    assert abs(float(sol.noise) - expected_noise) <= 1e-12 * expected_noise
    far = theta > OUTLIER_SIGMAS * expected_noise
    assert np.array_equal(np.asarray(sol.outliers)[far], far[far])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_near_rotation_is_the_polar_factor_of_measurements_with_rounding(dtype):
    """Newton-Schulz steps give scipy's polar factor for matrices up to ROTATION_ATOL / 2
    off SO(3), to rounding; the flag is is_rotation's."""
    from scipy.linalg import polar

    from so3jax._solvers.checks import ROTATION_ATOL, near_rotation

    rng = np.random.default_rng(5)
    R = random_rotations(200, 6)
    size = np.geomspace(1e-12, ROTATION_ATOL / 2, 200)[:, None, None]
    M = R + size * rng.uniform(-1, 1, size=(200, 3, 3)) / 3
    flag, X = near_rotation(jnp.asarray(M, dtype))
    assert X.dtype == dtype
    expected = np.stack([polar(m.astype(dtype).astype(np.float64))[0] for m in M])
    # scipy's SVD-based factor itself differs from so3jax.project by up to 18 eps here.
    tol = 32 * np.finfo(dtype).eps
    assert np.abs(np.asarray(X, np.float64) - expected).max() <= tol
    expected_flag = so3.is_rotation(jnp.asarray(M, dtype), atol=ROTATION_ATOL)
    np.testing.assert_array_equal(np.asarray(flag), np.asarray(expected_flag))
