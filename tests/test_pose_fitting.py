"""examples/pose_fitting.py at tiny sizes, against independent oracles.

Oracles: float64 NumPy SVD (Kabsch) and ``so3jax.umeyama`` for the 3D-3D fit,
``scipy.optimize.least_squares`` started at the truth for PnP, the BAL file's own
poses and reprojection cost for the real data, closed forms for the Jacobians.
"""

from __future__ import annotations

import functools
import importlib.util
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

import so3jax as so3

from helpers import random_rotations, rotation_angle_error


def _load_example():
    path = Path(__file__).resolve().parents[1] / "examples" / "pose_fitting.py"
    name = "so3jax_example_pose_fitting"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


pf = _load_example()

K = np.array([500.0, 500.0, 320.0, 240.0])


def kabsch(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """float64 NumPy Kabsch: argmin_R sum |R (p - mean p) - (q - mean q)|^2."""
    Pc = P - P.mean(-2, keepdims=True)
    Qc = Q - Q.mean(-2, keepdims=True)
    U, _, Vt = np.linalg.svd(np.einsum("...ni,...nj->...ij", Qc, Pc))
    D = np.ones(U.shape[:-1])
    D[..., 2] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


def degrees(R1, R2) -> np.ndarray:
    return np.degrees(rotation_angle_error(R1, R2))


# ---------------------------------------------------------------------------
# The linearised rotation Jacobian
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["jacfwd", "jacrev"])
def test_rigid_jacobian_at_zero_is_apply_jacobian(dtype, mode):
    rng = np.random.default_rng(1)
    R0 = jnp.asarray(random_rotations(1, seed=2)[0], dtype)
    t0 = jnp.asarray(rng.normal(size=3), dtype)
    P = jnp.asarray(rng.normal(size=(6, 3)), dtype)
    Q = jnp.asarray(rng.normal(size=(6, 3)), dtype)
    zero = jnp.zeros(3, dtype)
    jac = getattr(jax, mode)(pf.rigid_residuals, argnums=(0, 1))
    J_w, J_t = jac(zero, zero, R0, t0, P, Q)
    assert J_w.dtype == dtype and J_w.shape == (6, 3, 3)
    # Exactly, not to a tolerance: the custom JVP is hat(dw) @ R0.
    np.testing.assert_array_equal(np.asarray(J_w), np.asarray(so3.apply_jacobian(R0, P)))
    np.testing.assert_array_equal(np.asarray(J_w), -np.asarray(so3.hat(so3.apply(R0, P))))
    np.testing.assert_array_equal(np.asarray(J_t), np.broadcast_to(np.eye(3), (6, 3, 3)))


def test_camera_jacobian_is_chain_rule(dtype, tol):
    rng = np.random.default_rng(3)
    R0 = jnp.asarray(random_rotations(1, seed=4)[0], dtype)
    X = jnp.asarray(rng.normal(size=(5, 3)), dtype)
    t0 = jnp.asarray([0.0, 0.0, 6.0], dtype) - so3.apply(R0, jnp.mean(X, 0))
    uv = jnp.zeros((5, 2), dtype)
    intr = jnp.asarray(K, dtype)
    zero = jnp.zeros(3, dtype)
    J_w = jax.jacrev(pf.camera_residuals)(zero, zero, R0, t0, X, uv, pf.pinhole, intr)
    # d pinhole / dP, closed form, times apply_jacobian.
    P = np.asarray(X, np.float64) @ np.asarray(R0, np.float64).T + np.asarray(t0, np.float64)
    x, y, z = P.T
    dproj = np.zeros((5, 2, 3))
    dproj[:, 0, 0], dproj[:, 0, 2] = K[0] / z, -K[0] * x / z**2
    dproj[:, 1, 1], dproj[:, 1, 2] = K[1] / z, -K[1] * y / z**2
    expected = dproj @ np.asarray(so3.apply_jacobian(R0, X), np.float64)
    np.testing.assert_allclose(np.asarray(J_w), expected, rtol=100 * tol, atol=100 * tol * K[0])


def test_retract_tangent_away_from_zero_is_left_trivialised():
    """Away from w = 0 the custom tangent is hat(dw) exp(w) R0, not the true derivative:
    the reason the solver re-centres."""
    R0 = jnp.asarray(random_rotations(1, seed=5)[0])
    w = jnp.array([0.3, -0.2, 0.5])
    dw = jnp.array([0.1, 0.4, -0.2])
    _, tangent = jax.jvp(pf.retract, (R0, w), (jnp.zeros((3, 3)), dw))
    R = np.asarray(so3.lplus(R0, w))
    np.testing.assert_allclose(np.asarray(tangent), np.asarray(so3.hat(dw)) @ R, atol=1e-15)
    h = 1e-6  # central differences of the true map
    fd = (np.asarray(so3.lplus(R0, w + h * dw)) - np.asarray(so3.lplus(R0, w - h * dw))) / (2 * h)
    J_l = np.asarray(so3.left_jacobian(w))
    np.testing.assert_allclose(fd, np.asarray(so3.hat(J_l @ np.asarray(dw))) @ R, atol=1e-8)
    assert np.abs(fd - np.asarray(tangent)).max() > 1e-3


# ---------------------------------------------------------------------------
# Robust losses
# ---------------------------------------------------------------------------


def test_rho_over_s_closed_forms_and_gradients(dtype, tol):
    c = 0.5
    s = np.array([0.0, 1e-30, 1e-12, 1e-6, 1e-3, 0.1, 0.25, 1.0, 100.0])
    s_j = jnp.asarray(s, dtype)
    huber = np.where(s <= c**2, 1.0, (2 * c * np.sqrt(s) - c**2) / np.where(s > 0, s, 1))
    u = s / c**2
    cauchy = np.where(u > 0, np.log1p(u) / np.where(u > 0, u, 1), 1.0)
    for rho, ref in [("huber", huber), ("cauchy", cauchy), (None, np.ones_like(s))]:
        f = jax.jit(lambda x, rho=rho: pf.rho_over_s(x, rho, c))
        got = f(s_j)
        assert got.dtype == dtype
        np.testing.assert_allclose(np.asarray(got, np.float64), ref, rtol=10 * tol, atol=0)
        grad = jax.jit(jax.vmap(jax.grad(f)))(s_j)
        assert np.all(np.isfinite(np.asarray(grad)))
    # d/ds (log1p(u)/u) at 0 is -1/(2 c^2).
    g0 = jax.grad(lambda x: pf.rho_over_s(x, "cauchy", c))(jnp.asarray(0.0, dtype))
    np.testing.assert_allclose(float(g0), -1 / (2 * c**2), rtol=10 * tol)
    with pytest.raises(ValueError, match="rho must be one of"):
        pf.rho_over_s(s_j, "tukey", c)


# ---------------------------------------------------------------------------
# 3D-3D
# ---------------------------------------------------------------------------


@functools.cache
def _rigid_data(outliers: float):
    return pf.make_rigid_problems(np.random.default_rng(11), 32, 30, 0.01, outliers)


# One jitted function per configuration, shared by the tests (compiling dominates).
def _fit_rigid_weighted(P, Q, R0, weights, rho=None):
    return pf.fit_rigid(P, Q, R0, weights=weights, rho=rho, scale=0.05)


_rigid = jax.jit(_fit_rigid_weighted, static_argnames="rho")
_rigid_vmapped = jax.jit(jax.vmap(_fit_rigid_weighted))


def _ones(d, dtype=np.float64):
    return np.ones(d["P"].shape[:-1], dtype)


@pytest.mark.parametrize("start", [90.0, 179.0])
def test_fit_rigid_matches_closed_form_float64(start):
    d = _rigid_data(0.0)
    R0 = pf.rotate_about_axis(np.random.default_rng(12), d["R"], start)
    assert np.allclose(degrees(R0, d["R"]), start)
    R, t, info = _rigid(d["P"], d["Q"], R0, _ones(d))
    assert R.dtype == np.float64 and R.shape == (32, 3, 3) and t.shape == (32, 3)
    assert np.all(np.asarray(info.success))
    assert np.all(np.asarray(info.result == optx.RESULTS.successful))
    R_ref = kabsch(d["P"], d["Q"])
    assert degrees(R, R_ref).max() < 1e-9
    t_ref = d["Q"].mean(1) - np.einsum("bij,bj->bi", R_ref, d["P"].mean(1))
    np.testing.assert_allclose(np.asarray(t), t_ref, atol=1e-11)
    _, R_u, t_u = so3.umeyama(d["Q"], d["P"], with_scale=False)
    assert degrees(R, R_u).max() < 1e-9
    np.testing.assert_allclose(np.asarray(t), np.asarray(t_u), atol=1e-11)
    # The cost reported is the least-squares cost of the oracle's pose.
    r = np.einsum("bij,bnj->bni", R_ref, d["P"]) + t_ref[:, None] - d["Q"]
    np.testing.assert_allclose(np.asarray(info.cost), (r**2).sum((1, 2)), rtol=1e-10)


def test_fit_rigid_float32_from_179():
    d = _rigid_data(0.0)
    R0 = pf.rotate_about_axis(np.random.default_rng(13), d["R"], 179.0)
    args = [np.asarray(x, np.float32) for x in (d["P"], d["Q"], R0, _ones(d))]
    R, t, info = _rigid(*args)
    assert R.dtype == np.float32 and t.dtype == np.float32 and info.cost.dtype == np.float32
    assert np.all(np.asarray(info.success))
    assert degrees(R, kabsch(d["P"], d["Q"])).max() < 1e-3


@pytest.mark.parametrize(
    "rho,start", [("huber", 90.0), ("huber", 179.0), ("cauchy", 90.0)], ids=str
)
def test_fit_rigid_robust_to_outliers(rho, start):
    d = _rigid_data(0.2)
    closed = degrees(kabsch(d["P"], d["Q"]), d["R"])
    assert closed.min() > 0.5  # the plain closed form is off on every problem
    R0 = pf.rotate_about_axis(np.random.default_rng(14), d["R"], start)
    R, t, info = _rigid(d["P"], d["Q"], R0, _ones(d), rho=rho)
    assert np.all(np.asarray(info.success))
    assert degrees(R, d["R"]).max() < 0.5


def test_fit_rigid_weights_mask_points():
    d = _rigid_data(0.2)
    P, Q, inlier = d["P"], d["Q"], d["inlier"]
    R0 = pf.rotate_about_axis(np.random.default_rng(15), d["R"], 90.0)
    R, t, info = _rigid(P, Q, R0, inlier.astype(np.float64))
    assert np.all(np.asarray(info.success))
    R_ref = np.stack([kabsch(P[b][inlier[b]], Q[b][inlier[b]]) for b in range(len(P))])
    assert degrees(R, R_ref).max() < 1e-9


@pytest.mark.parametrize("batch", [(), (1,), (3, 1, 2, 1)], ids=str)
def test_fit_rigid_batch_shapes(batch):
    rng = np.random.default_rng(15)
    n = int(np.prod(batch))
    d = pf.make_rigid_problems(rng, n, 8, 0.01)
    P = d["P"].reshape(batch + (8, 3))
    Q = d["Q"].reshape(batch + (8, 3))
    # Eagerly (no jit): the eager path is tested here.
    R, t, info = pf.fit_rigid(P, Q, so3.identity(dtype=np.float64))
    assert R.shape == batch + (3, 3) and t.shape == batch + (3,)
    assert info.success.shape == batch and info.cost.shape == batch
    R_ref = kabsch(d["P"], d["Q"]).reshape(batch + (3, 3))
    assert degrees(R, R_ref).max() < 1e-9


def test_fit_vmap_agrees_with_batched_jit(dtype):
    """jax.vmap of the one-problem fit == the internally batched fit, both under jit."""
    d = _rigid_data(0.0)
    R0 = pf.rotate_about_axis(np.random.default_rng(16), d["R"], 90.0)
    args = [np.asarray(x, dtype) for x in (d["P"], d["Q"], R0, _ones(d))]
    batched = _rigid(*args)
    vmapped = _rigid_vmapped(*args)
    atol = 1e-6 if dtype == np.float32 else 1e-14
    for a, b in zip(batched[:2], vmapped[:2], strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=atol, rtol=0)
    np.testing.assert_array_equal(np.asarray(batched[2].success), np.asarray(vmapped[2].success))


@pytest.mark.parametrize("chunk", [1, 32], ids=["lax.map", "one vmap"])
def test_fit_chunked_equals_one_vmap(chunk):
    """Batches larger than ``chunk`` go through lax.map over chunks (default 8), chunk=1
    through a plain lax.map, chunk >= batch through one vmap: same answers, same steps."""
    d = _rigid_data(0.0)
    R0 = pf.rotate_about_axis(np.random.default_rng(17), d["R"], 90.0)
    chunked = _rigid(d["P"], d["Q"], R0, _ones(d))
    other = jax.jit(functools.partial(pf.fit_rigid, chunk=chunk))(d["P"], d["Q"], R0)
    np.testing.assert_allclose(np.asarray(other[0]), np.asarray(chunked[0]), atol=1e-14, rtol=0)
    np.testing.assert_array_equal(np.asarray(other[2].steps), np.asarray(chunked[2].steps))


def test_shape_errors():
    P = np.zeros((5, 3))
    with pytest.raises(ValueError, match=r"fit_rigid: expected P of shape \(\.\.\., n, 3\)"):
        pf.fit_rigid(np.zeros((5, 2)), P)
    with pytest.raises(ValueError, match="fit_rigid: P and Q need the same n"):
        pf.fit_rigid(P, np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"fit_rigid: expected R0 of shape \(\.\.\., 3, 3\)"):
        pf.fit_rigid(P, P, np.eye(4))
    with pytest.raises(ValueError, match=r"fit_camera_pose: expected uv of shape \(\.\.\., n, 2\)"):
        pf.fit_camera_pose(P, P)


# ---------------------------------------------------------------------------
# Camera pose (PnP)
# ---------------------------------------------------------------------------


def _scipy_pnp(X, uv, R, t):
    """float64 scipy least_squares on the same reprojection residual, started at the truth."""

    def residual(x):
        P = X @ Rotation.from_rotvec(x[:3]).as_matrix().T + x[3:]
        return (P[:, :2] / P[:, 2:] * K[:2] + K[2:] - uv).ravel()

    x0 = np.concatenate([Rotation.from_matrix(R).as_rotvec(), t])
    sol = least_squares(residual, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return Rotation.from_rotvec(sol.x[:3]).as_matrix(), sol.x[3:], 2 * sol.cost


@functools.cache
def _pnp_data():
    return pf.make_pnp_problems(np.random.default_rng(21), 100, 12, 1.0, tuple(K))


def _fit_pnp(X, uv, R0, t0):
    return pf.fit_camera_pose(X, uv, pf.pinhole, jnp.asarray(K), R0, t0)


def test_fit_camera_pose_from_90_degrees():
    d = _pnp_data()
    R0, t0 = pf.start_about_centroid(np.random.default_rng(22), d["X"], d["R"], d["t"], 90.0)
    R, t, info = jax.jit(_fit_pnp)(d["X"], d["uv"], R0, t0)
    assert np.all(np.asarray(info.success))
    ref = [_scipy_pnp(d["X"][b], d["uv"][b], d["R"][b], d["t"][b]) for b in range(100)]
    R_ref = np.stack([r[0] for r in ref])
    t_ref = np.stack([r[1] for r in ref])
    cost_ref = np.array([r[2] for r in ref])
    # scipy itself stops ~1e-7 deg from the minimum here (ill-conditioned rotation-translation
    # coupling of a narrow field of view): compare poses to 1e-6 deg, costs to 1e-12.
    assert np.all(np.asarray(info.cost) <= cost_ref * (1 + 1e-12))
    assert degrees(R, R_ref).max() < 1e-6
    np.testing.assert_allclose(np.asarray(t), t_ref, atol=1e-7)
    assert degrees(R, d["R"]).max() < 5.0  # and near the truth (1 px noise)


def test_fit_camera_pose_float32():
    d = _pnp_data()
    R0, t0 = pf.start_about_centroid(np.random.default_rng(23), d["X"], d["R"], d["t"], 90.0)
    X, uv, R0, t0 = (np.asarray(a[:20], np.float32) for a in (d["X"], d["uv"], R0, t0))
    R, t, info = jax.jit(_fit_pnp)(X, uv, R0, t0)
    assert R.dtype == np.float32
    assert np.all(np.asarray(info.success))
    ref = np.stack([_scipy_pnp(d["X"][b], d["uv"][b], d["R"][b], d["t"][b])[0] for b in range(20)])
    assert degrees(R, ref).max() < 1e-2


def test_fit_camera_pose_hopeless_start_is_reported():
    """Every point behind the camera at the start: no wrong answer may claim success."""
    d = _pnp_data()
    R0, _ = pf.start_about_centroid(np.random.default_rng(24), d["X"], d["R"], d["t"], 179.0)
    c = d["X"].mean(1)
    t0 = -(np.einsum("bij,bj->bi", d["R"], c) + d["t"]) - np.einsum("bij,bj->bi", R0, c)
    P0 = np.einsum("bij,bnj->bni", R0, d["X"]) + t0[:, None]
    assert np.all(P0[..., 2] < 0)
    R, t, info = jax.jit(_fit_pnp)(d["X"], d["uv"], R0, t0)
    ok = np.asarray(info.success)
    wrong = degrees(R, d["R"]) > 5.0
    assert wrong.sum() > 50  # the start is really hopeless for most problems
    assert not np.any(ok & wrong)
    assert np.all(np.asarray(info.result != optx.RESULTS.successful)[~ok])


# ---------------------------------------------------------------------------
# Real data: BAL cameras from the gtsam wheel
# ---------------------------------------------------------------------------


def test_bal_cameras_recovered():
    gtsam = pytest.importorskip("gtsam")
    bal = pf.load_bal(gtsam.findExampleDataFile("dubrovnik-3-7-pre"))
    p = pf.bal_pose_problems(bal)
    assert p["X"].shape[0] == 3
    R0, t0 = pf.start_about_centroid(np.random.default_rng(31), p["X"], p["R"], p["t"], 60.0)
    R, t, info = jax.jit(pf.fit_bal_cameras)(p, R0, t0)
    assert np.all(np.asarray(info.success))
    assert degrees(R, p["R"]).max() < 2.0
    # The fit explains the observations at least as well as the file's poses
    # (reprojection cost computed here in NumPy with the BAL model).
    for c in range(3):
        m = p["weights"][c] > 0
        Pc = p["X"][c][m] @ p["R"][c].T + p["t"][c]
        q = -Pc[:, :2] / Pc[:, 2:]
        r2 = (q**2).sum(1, keepdims=True)
        f, k1, k2 = p["camera"][c]
        file_cost = ((f * (1 + k1 * r2 + k2 * r2**2) * q - p["uv"][c][m]) ** 2).sum()
        assert float(info.cost[c]) <= file_cost
