"""Tests of examples/rotation_averaging.py at tiny sizes.

Oracles: the known rotations of synthetic graphs (numpy/scipy generated), scipy's
quaternion and Euler conversions for the loaders, gtsam's own parser for the EDGE3
convention, plain JAX autodiff for the Jacobians and the gradient of the cost.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from helpers import BATCH_SHAPES, assert_finite, check_transforms, random_rotations

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "rotation_averaging.py"


def _load_example():
    name = "so3jax_example_rotation_averaging"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, EXAMPLE)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


ra = _load_example()

# Every solver test uses graphs of the same size, so each jitted stage compiles once;
# m = 117 edges is not a multiple of 4, so the sharded solve pads.
N, DEGREE = 30, 7.8

# optimistix/lineax internals mix dtypes: run the solver tests under standard promotion.
solver = pytest.mark.usefixtures("standard_promotion")


def _gauge_free_error(R, R_true) -> np.ndarray:
    """Angles (rad) between R_i and R_true_0^T R_true_i (the gauge R_0 = I), via scipy."""
    target = np.swapaxes(R_true[0], -1, -2) @ R_true
    rel = np.swapaxes(np.asarray(R, np.float64), -1, -2) @ target
    return Rotation.from_matrix(rel).magnitude()


# ---------------------------------------------------------------------------
# Residuals and their Jacobians
# ---------------------------------------------------------------------------


def _edge_case_inputs(m: int, dtype):
    """Tangents and fixed matrices with E = I, tiny and near-pi residuals, and random ones."""
    rng = np.random.default_rng(3)
    R_k = random_rotations(m, seed=11)
    w_i = rng.normal(size=(m, 3)) * 0.3
    w_j = rng.normal(size=(m, 3)) * 0.3
    w_i[:2] = 0.0
    w_j[:2] = 0.0
    # A such that E = R_k^T exp(-w_i) A exp(w_j) is exactly chosen: I, 1e-9 rad, pi - 1e-4.
    targets = [np.eye(3), Rotation.from_rotvec([1e-9, 0, 0]).as_matrix()]
    targets += [Rotation.from_rotvec([0, 0, np.pi - 1e-4]).as_matrix()]
    targets += list(random_rotations(m - 3, seed=12))
    Ei = Rotation.from_rotvec(-w_i).as_matrix()
    Ej = Rotation.from_rotvec(w_j).as_matrix()
    A = np.linalg.inv(Ei) @ R_k @ np.stack(targets) @ np.linalg.inv(Ej)
    return [jnp.asarray(x, dtype) for x in (w_i, w_j, A, R_k)], np.stack(targets)


def test_jacobians_match_jacfwd_of_plain_residual(dtype):
    args = _edge_case_inputs(8, dtype)[0]
    tol = 1e-12 if dtype == np.float64 else 2e-5
    pairs = [
        (ra.geodesic_residual, ra.geodesic_residual_plain),
        (ra.chordal_residual, ra.chordal_residual_plain),
    ]

    @jax.jit
    def jacobians(*a):
        out = []
        for fast, plain in pairs:
            out.append(jax.vmap(jax.jacfwd(fast, argnums=(0, 1)))(*a))
            out.append(jax.vmap(jax.jacfwd(plain, argnums=(0, 1)))(*a))
            out.append(jax.vmap(jax.jacrev(fast, argnums=(0, 1)))(*a))
        return out

    J = jacobians(*args)
    for k in range(len(pairs)):
        for J_fast, J_plain, J_rev in zip(J[3 * k], J[3 * k + 1], J[3 * k + 2], strict=True):
            assert J_fast.dtype == dtype
            assert_finite(J_fast, "custom Jacobian")
            # Row 2 is a rotation by pi - 1e-4, where float32 loses digits in the plain
            # autodiff reference (log's Jacobian grows like 1 / (pi - t)).
            atol = tol * 1e3 if dtype == np.float32 else tol
            np.testing.assert_allclose(J_fast, J_plain, atol=atol)
            np.testing.assert_allclose(J_rev, J_fast, atol=tol)


def test_residual_values_against_scipy():
    (w_i, w_j, A, R_k), E = _edge_case_inputs(8, np.float64)
    r_geo = np.asarray(ra.geodesic_residual(w_i, w_j, A, R_k))
    np.testing.assert_allclose(r_geo, Rotation.from_matrix(E).as_rotvec(), atol=1e-12)
    # Chordal form: |r|^2 = ||R_i R_k - R_j||_F^2 = ||E - I||_F^2 (closed form in numpy).
    r_ch = np.asarray(ra.chordal_residual(w_i, w_j, A, R_k))
    frob = np.sum((E - np.eye(3)) ** 2, axis=(-1, -2))
    np.testing.assert_allclose(np.sum(r_ch**2, -1), frob, rtol=1e-12, atol=1e-24)


@pytest.mark.parametrize("batch", BATCH_SHAPES, ids=str)
def test_residual_batch_shapes(batch):
    n = int(np.prod(batch))
    (w_i, w_j, A, R_k), _ = _edge_case_inputs(max(n, 4), np.float64)
    args = [x[:n].reshape(batch + x.shape[1:]) for x in (w_i, w_j, A, R_k)]
    for fn in (ra.geodesic_residual, ra.chordal_residual):
        assert jax.jit(fn)(*args).shape == batch + (3,)


def test_residual_transforms_and_gradients():
    (w_i, w_j, A, R_k), _ = _edge_case_inputs(6, np.float64)
    for fn in (ra.geodesic_residual, ra.chordal_residual):
        check_transforms(fn, w_i, w_j, A, R_k)
        grads = jax.jit(jax.grad(lambda *a, f=fn: jnp.sum(f(*a) ** 2), argnums=(0, 1)))(
            w_i, w_j, A, R_k
        )
        assert_finite(grads, "gradient at E = I, tiny and near-pi residuals")


# ---------------------------------------------------------------------------
# Solver
# ---------------------------------------------------------------------------


@solver
def test_noise_free_graph_recovered_by_chordal_init(dtype):
    data = ra.synthetic_graph(N, degree=DEGREE, noise_deg=0.0, seed=4)
    R, info = ra.average_rotations(data["edges"], data["R_rel"].astype(dtype), N, refine=False)
    assert R.dtype == dtype and R.shape == (N, 3, 3)
    assert info["cg_converged"]
    err = _gauge_free_error(R, data["R_true"])
    assert err.max() < (1e-10 if dtype == np.float64 else 2e-5), err.max()
    np.testing.assert_array_equal(np.asarray(R[0]), np.eye(3))  # the gauge


def _cost_gradient(R, edges, R_rel, cost):
    """Gradient of the cost in right-perturbation coordinates, by plain JAX autodiff."""
    import so3jax as so3

    i, j = edges[:, 0], edges[:, 1]

    def f(d):
        Rd = R @ so3.exp(d)
        if cost == "geodesic":
            return jnp.sum(so3.log(jnp.swapaxes(Rd[i] @ R_rel, -1, -2) @ Rd[j]) ** 2)
        return jnp.sum((Rd[i] @ R_rel - Rd[j]) ** 2)  # the Frobenius form, not the q form

    return jax.jit(jax.grad(f))(jnp.zeros((R.shape[0], 3), R.dtype))


@solver
@pytest.mark.parametrize("cost", ["geodesic", "chordal"])
def test_refinement_is_a_stationary_point(cost):
    data = ra.synthetic_graph(N, degree=DEGREE, noise_deg=3.0, seed=5)
    edges, R_rel = jnp.asarray(data["edges"]), jnp.asarray(data["R_rel"])
    R, info = ra.average_rotations(edges, R_rel, N, cost=cost)
    assert all(info["converged"])
    g_init = np.linalg.norm(_cost_gradient(info["R_chordal"], edges, R_rel, cost)[1:])
    g = np.linalg.norm(_cost_gradient(R, edges, R_rel, cost)[1:])  # node 0 is held fixed
    assert g < 1e-8 * max(g_init, 1.0), (g, g_init)
    assert (
        info["costs"][-1][0 if cost == "geodesic" else 1]
        <= info["costs"][0][0 if cost == "geodesic" else 1]
    )
    # Noise 3 deg rms on the edges: the estimate is within a few degrees of the truth.
    assert np.rad2deg(np.median(_gauge_free_error(R, data["R_true"]))) < 4.0


@solver
def test_float32_solve_keeps_dtype():
    data = ra.synthetic_graph(N, degree=DEGREE, noise_deg=2.0, seed=6)
    R, info = ra.average_rotations(data["edges"], data["R_rel"].astype(np.float32), N)
    assert R.dtype == np.float32
    assert np.rad2deg(np.median(_gauge_free_error(R, data["R_true"]))) < 3.0


@solver
def test_robust_mode_rejects_30_percent_outliers():
    data = ra.synthetic_graph(N, degree=DEGREE, noise_deg=2.0, outlier_fraction=0.3, seed=7)
    assert abs(data["outlier"].mean() - 0.3) < 0.01
    args = (data["edges"], data["R_rel"], N)
    R_ls, _ = ra.average_rotations(*args, max_outer=1)
    R_rob, info = ra.average_rotations(*args, robust="geman_mcclure")
    err_ls = np.rad2deg(_gauge_free_error(R_ls, data["R_true"]))
    err_rob = np.rad2deg(_gauge_free_error(R_rob, data["R_true"]))
    # Nodes whose edges are mostly outliers cannot be recovered by any method; judge
    # the nodes with a majority of inlier edges.
    edges, outlier = data["edges"], data["outlier"]
    incident = (edges[:, 0, None] == np.arange(N)) | (edges[:, 1, None] == np.arange(N))
    good = (incident & ~outlier[:, None]).sum(0) > (incident & outlier[:, None]).sum(0)
    assert good.sum() >= 0.8 * N
    # Within the noise level (2 deg rms per edge) with the robust kernel, far off without.
    assert np.median(err_rob[good]) < 2.0 and err_rob[good].max() < 5.0, err_rob
    assert np.median(err_ls[good]) > 10.0, err_ls
    # The IRLS weights single out the outliers among the edges between good nodes.
    w = np.asarray(info["weights"])
    between_good = good[edges[:, 0]] & good[edges[:, 1]]
    assert w[outlier & between_good].max() < 0.05 < w[~outlier & between_good].min()


def test_kernel_weights_closed_forms():
    a = jnp.asarray([0.0, 0.01, 0.1, 1.0])
    c = 0.1
    np.testing.assert_allclose(ra._kernel_weights(a, "cauchy", c, 1e-6), 1 / (1 + (a / c) ** 2))
    np.testing.assert_allclose(
        ra._kernel_weights(a, "geman_mcclure", c, 1e-6), (c**2 / (c**2 + a**2)) ** 2
    )
    np.testing.assert_allclose(ra._kernel_weights(a, "l1", c, 1e-6)[1:], 1e-6 / a[1:])


def test_input_errors():
    R_rel = np.tile(np.eye(3), (4, 1, 1))
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])
    with pytest.raises(ValueError, match=r"R_rel of shape \(m, 3, 3\), got \(4, 3\)"):
        ra.average_rotations(edges, R_rel[:, 0], 4)
    with pytest.raises(ValueError, match=r"edges of shape \(4, 2\)"):
        ra.average_rotations(edges[:3], R_rel, 4)
    with pytest.raises(ValueError, match="integer edges"):
        ra.average_rotations(edges.astype(float), R_rel, 4)
    with pytest.raises(ValueError, match="unknown robust kernel 'huber'"):
        ra.average_rotations(edges, R_rel, 4, robust="huber")


def test_evaluate_aligns_with_robust_median():
    R_gt = random_rotations(40, seed=21)
    G = Rotation.from_rotvec([0.3, -1.0, 2.0]).as_matrix()
    R_est = G.T @ R_gt  # the same rotations in another gauge
    # Five nodes badly wrong: the L1 median alignment ignores them.
    R_est[:5] = random_rotations(5, seed=22)
    res = ra.evaluate(jnp.asarray(R_est), jnp.asarray(R_gt))
    assert res["median_deg"] < 1e-9
    np.testing.assert_allclose(np.asarray(res["alignment"]), G, atol=1e-9)
    assert res["max_deg"] > 1.0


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
    g = ra.load_pose_graph(path)
    assert g.num_nodes == 3
    np.testing.assert_array_equal(g.node_ids, [0, 1, 5])
    np.testing.assert_array_equal(g.edges, [[0, 1], [1, 2]])
    expected = Rotation.from_quat([[0.1, 0.2, 0.3, 0.927362], [0, 0, 0.7071068, 0.7071068]])
    np.testing.assert_allclose(g.R_rel, expected.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(g.t_rel, [[1, 0, 0], [1, 0, 0]])
    np.testing.assert_allclose(
        g.R_nodes[2], Rotation.from_quat([-0.5, 0.5, 0.5, 0.5]).as_matrix(), atol=1e-12
    )


def test_load_edge3_convention(tmp_path):
    rng = np.random.default_rng(8)
    angles = rng.uniform(-3, 3, size=(4, 3))  # roll, pitch, yaw
    lines = [
        f"EDGE3 {k} {k + 1} 0.1 0.2 0.3 {r} {p} {y}" + " 1" * 21
        for k, (r, p, y) in enumerate(angles)
    ]
    path = tmp_path / "edges.txt"
    path.write_text("\n".join(lines) + "\n")
    g = ra.load_pose_graph(path)
    # Rz(yaw) Ry(pitch) Rx(roll): scipy's intrinsic "ZYX" with (yaw, pitch, roll).
    expected = Rotation.from_euler("ZYX", angles[:, ::-1]).as_matrix()
    np.testing.assert_allclose(g.R_rel, expected, atol=1e-12)
    assert g.R_nodes is None and g.num_nodes == 5


@pytest.mark.parametrize(
    "bad, message",
    [
        ("EDGE3 0 1 0.1 0.2 0.3 0.1 0.2\n", r":3: EDGE3 needs 8 fields, got 7"),
        (
            "EDGE_SE3:QUAT 0 1 1 0 0 0 0 x 1\n",
            r":3: EDGE_SE3:QUAT has a field that is not a number",
        ),
        ("EDGE_SE2 0 1 1 0 0\n", r":3: unknown tag 'EDGE_SE2'"),
        ("EDGE3 0 1.5 0 0 0 0 0 0\n", r":3: EDGE3 has a field that is not a number"),
    ],
)
def test_loader_errors_name_the_line(tmp_path, bad, message):
    path = tmp_path / "bad.txt"
    path.write_text("EDGE3 0 1 0 0 0 0 0 0\n# comment\n" + bad)
    with pytest.raises(ValueError, match=message):
        ra.load_pose_graph(path)


def test_loader_rejects_file_without_edges(tmp_path):
    path = tmp_path / "empty.g2o"
    path.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="no edges"):
        ra.load_pose_graph(path)


def test_chain_rotations_recovers_truth():
    data = ra.synthetic_graph(15, degree=4, noise_deg=0.0, seed=9)
    R = ra.chain_rotations(data["edges"], data["R_rel"], 15)
    assert _gauge_free_error(R, data["R_true"]).max() < 1e-12


def test_sphere2500_ground_truth_convention():
    gtsam = pytest.importorskip("gtsam")
    path = gtsam.findExampleDataFile("sphere2500_groundtruth.txt")
    g = ra.load_pose_graph(path)
    assert g.num_nodes == 2500 and len(g.edges) == 4949
    # Our reading of the angles agrees with gtsam's own parser.
    factors = gtsam.parse3DFactors(path)
    theirs = np.stack([f.measured().rotation().matrix() for f in factors])
    np.testing.assert_allclose(g.R_rel, theirs, atol=1e-12)
    # Chained from node 0 along a spanning tree, the ground truth satisfies every
    # edge, loop closures included (the file has 6 significant digits).
    R = ra.chain_rotations(g.edges, g.R_rel, g.num_nodes)
    angles = np.asarray(ra.edge_angles(jnp.asarray(R), jnp.asarray(g.edges), jnp.asarray(g.R_rel)))
    assert np.rad2deg(angles.max()) < 1e-3
    # The other common reading (roll, pitch, yaw about x, y, z, extrinsic) breaks them.
    raw = np.loadtxt(path, usecols=range(1, 9))
    wrong = Rotation.from_euler("xyz", raw[:, 5:8][:, ::-1]).as_matrix()
    R_w = ra.chain_rotations(g.edges, wrong, g.num_nodes)
    angles_w = np.asarray(
        ra.edge_angles(jnp.asarray(R_w), jnp.asarray(g.edges), jnp.asarray(wrong))
    )
    assert np.rad2deg(angles_w.max()) > 1.0


# ---------------------------------------------------------------------------
# Sharding
# ---------------------------------------------------------------------------

SHARDED = textwrap.dedent(
    """
    import importlib.util, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from jax.sharding import Mesh
    spec = importlib.util.spec_from_file_location("rotation_averaging", {example!r})
    ra = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ra)
    assert len(jax.devices()) == 4, jax.devices()
    data = np.load({data!r})
    mesh = Mesh(np.array(jax.devices()), ("edges",))
    R, info = ra.average_rotations(data["edges"], data["R_rel"], {n}, mesh=mesh, **{kw!r})
    np.savez({out!r}, R=np.asarray(R), cost=info["cost"], iterations=info["iterations"],
             devices=len(info["edge_devices"]))
    """
)


@solver
def test_sharded_solve_matches_single_device(tmp_path):
    data = ra.synthetic_graph(N, degree=DEGREE, noise_deg=3.0, outlier_fraction=0.1, seed=10)
    assert len(data["edges"]) % 4 != 0  # the sharded solve pads the edge arrays
    # Both stages and the IRLS loop (Cauchy weights, no L1 start, 3 re-weightings).
    kw = dict(robust="cauchy", l1_init=False, irls_iterations=3, irls_tol=0.0)
    R1, info1 = ra.average_rotations(data["edges"], data["R_rel"], N, **kw)
    np.savez(tmp_path / "graph.npz", edges=data["edges"], R_rel=data["R_rel"])
    code = SHARDED.format(
        example=str(EXAMPLE),
        data=str(tmp_path / "graph.npz"),
        out=str(tmp_path / "sharded.npz"),
        n=N,
        kw=kw,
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
    assert int(sharded["devices"]) == 4
    assert int(sharded["iterations"]) == info1["iterations"] == 3
    np.testing.assert_allclose(sharded["R"], np.asarray(R1), atol=1e-9)
    assert abs(float(sharded["cost"]) - info1["cost"]) <= 1e-12 * info1["cost"]
