"""so3jax.fitting against independent oracles.

Oracles: float64 NumPy SVD (Kabsch) for 3D-3D, ``scipy.optimize.least_squares`` for PnP,
closed-form derivatives of the camera models written here in NumPy, jax.jacfwd and
jax.jacrev of the residuals through the retraction, the BAL file's own poses.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

import so3jax as so3
from so3jax import fitting

from helpers import random_rotations, rotation_angle_error

K = np.array([500.0, 500.0, 320.0, 240.0])

# optimistix and lineax are written for standard dtype promotion.
pytestmark = pytest.mark.usefixtures("standard_promotion")


def kabsch(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """float64 NumPy Kabsch: argmin_R sum |R (p - mean p) - (q - mean q)|^2."""
    Pc = P - P.mean(-2, keepdims=True)
    Qc = Q - Q.mean(-2, keepdims=True)
    U, _, Vt = np.linalg.svd(np.einsum("...ni,...nj->...ij", Qc, Pc))
    D = np.ones(U.shape[:-1])
    D[..., 2] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


def degrees(R1, R2) -> np.ndarray:
    return np.degrees(rotation_angle_error(np.asarray(R1, np.float64), np.asarray(R2, np.float64)))


def _pose(seed: int, dtype, near_pi: bool = False):
    R = random_rotations(1, seed=seed)[0]
    if near_pi:  # a rotation by pi - 1e-6
        R = Rotation.from_rotvec((np.pi - 1e-6) * np.array([0.6, 0.0, 0.8])).as_matrix()
    t = np.random.default_rng(seed).normal(size=3)
    return jnp.asarray(R, dtype), jnp.asarray(t, dtype)


# ---------------------------------------------------------------------------
# The linearisation: exact apply_jacobian blocks at every point
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["jacfwd", "jacrev"])
@pytest.mark.parametrize("near_pi", [False, True], ids=["random", "near_pi"])
def test_rigid_jacobian_is_apply_jacobian_at_any_pose(dtype, mode, near_pi):
    """d/d delta of the residual through the solver's retraction, at delta = 0 of an
    arbitrary pose (an iterate), equals [apply_jacobian(R, p_i), I]."""
    R, t = _pose(2, dtype, near_pi)
    rng = np.random.default_rng(1)
    P = jnp.asarray(rng.normal(size=(6, 3)), dtype)
    Q = jnp.asarray(rng.normal(size=(6, 3)), dtype)

    def chart(delta):
        return fitting.rigid_residuals(fitting.retract((R, t), delta), (P, Q))

    J = getattr(jax, mode)(chart)(jnp.zeros(6, dtype))
    assert J.dtype == dtype and J.shape == (6, 3, 6)
    r, J_closed = fitting.rigid_jacobian((R, t), (P, Q))
    expected = np.concatenate(
        [-np.asarray(so3.hat(so3.apply(R, P))), np.broadcast_to(np.eye(3), (6, 3, 3))], -1
    )
    tol = 1e-14 if dtype == np.float64 else 1e-5
    np.testing.assert_allclose(np.asarray(J), expected, atol=tol)
    np.testing.assert_allclose(np.asarray(J_closed), expected, atol=tol)
    np.testing.assert_array_equal(
        np.asarray(J_closed[..., :3]), np.asarray(so3.apply_jacobian(R, P))
    )
    np.testing.assert_allclose(np.asarray(r), np.asarray(chart(jnp.zeros(6, dtype))), atol=tol)


@pytest.mark.parametrize("loss", [None, "huber", "cauchy", "geman_mcclure"])
def test_rigid_normal_equations_are_those_of_the_jacobian(loss):
    R, t = _pose(3, np.float64)
    rng = np.random.default_rng(2)
    P, Q = rng.normal(size=(40, 3)), rng.normal(size=(40, 3))
    w = rng.uniform(0, 2, size=40)
    robust = fitting.RobustLoss(loss, 0.7)
    half, g, H = fitting.rigid_normal_equations((R, t), (P, Q, w), robust)
    r, J = fitting.rigid_jacobian((R, t), (P, Q, w))
    # NumPy oracle of the IRLS normal equations from the block Jacobian.
    r, J = np.asarray(r), np.asarray(J)
    s = (r**2).sum(-1)
    W = np.asarray(robust.weight(s))
    np.testing.assert_allclose(np.asarray(g), np.einsum("n,ndk,nd->k", W, J, r), atol=1e-12)
    np.testing.assert_allclose(np.asarray(H), np.einsum("n,ndk,ndl->kl", W, J, J), atol=1e-12)
    np.testing.assert_allclose(float(half), 0.5 * np.asarray(robust.rho(s)).sum(), rtol=1e-13)


def _pinhole_derivative_numpy(P):
    x, y, z = P.T
    D = np.zeros((len(P), 2, 3))
    D[:, 0, 0], D[:, 0, 2] = K[0] / z, -K[0] * x / z**2
    D[:, 1, 1], D[:, 1, 2] = K[1] / z, -K[1] * y / z**2
    return D


def test_camera_jacobian_is_chain_rule(dtype, tol):
    R, _ = _pose(4, dtype)
    X = jnp.asarray(np.random.default_rng(3).normal(size=(5, 3)), dtype)
    t = jnp.asarray([0.0, 0.0, 6.0], dtype) - so3.apply(R, jnp.mean(X, 0))
    uv = jnp.zeros((5, 2), dtype)
    res = fitting.Reprojection(fitting.pinhole)
    args = (X, uv, jnp.asarray(K, dtype))
    _, J = res.jacobian((R, t), args)
    J_ad = jax.jacrev(lambda d: res(fitting.retract((R, t), d), args))(jnp.zeros(6, dtype))
    P = np.asarray(X, np.float64) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
    pose = np.concatenate(
        [np.asarray(so3.apply_jacobian(R, X), np.float64), np.broadcast_to(np.eye(3), (5, 3, 3))],
        -1,
    )
    expected = _pinhole_derivative_numpy(P) @ pose
    for got in (J, J_ad):
        np.testing.assert_allclose(np.asarray(got), expected, rtol=100 * tol, atol=100 * tol * K[0])


def test_bal_derivative_matches_jacfwd():
    rng = np.random.default_rng(5)
    P = jnp.asarray(rng.normal(size=(7, 3)) + [0, 0, -5])
    camera = jnp.asarray([400.0, -0.2, 0.05])
    from so3jax.fitting._residuals import camera_derivative

    closed = camera_derivative(fitting.bal_project, P, camera)
    auto = jax.vmap(jax.jacfwd(lambda p: fitting.bal_project(p, camera)))(P)
    np.testing.assert_allclose(np.asarray(closed), np.asarray(auto), rtol=1e-12, atol=1e-9)


def test_retract_moves_rotations_on_the_left_and_arrays_by_addition():
    R, t = _pose(6, np.float64)
    delta = jnp.asarray([0.1, -0.2, 0.3, 1.0, 2.0, 3.0])
    R2, t2 = fitting.retract((R, t), delta)
    np.testing.assert_allclose(np.asarray(R2), np.asarray(so3.exp(delta[:3]) @ R), atol=1e-15)
    np.testing.assert_allclose(np.asarray(t2), np.asarray(t + delta[3:]), atol=1e-15)
    assert fitting.tangent_size((R, t)) == 6
    # A (3, 3) leaf that is not a rotation, declared so.
    A = jnp.eye(3)
    moved = fitting.retract((R, A), jnp.arange(12.0), rotations=(True, False))
    np.testing.assert_allclose(np.asarray(moved[1]), np.eye(3) + np.arange(3, 12.0).reshape(3, 3))
    with pytest.raises(ValueError, match="one flag per leaf"):
        fitting.retract((R, A), jnp.zeros(12), rotations=(True,))


# ---------------------------------------------------------------------------
# 3D-3D
# ---------------------------------------------------------------------------


@functools.cache
def _rigid_data(outliers: float):
    return fitting.synthetic_rigid_problems(np.random.default_rng(11), 32, 30, 0.01, outliers)


@pytest.mark.parametrize("start", [90.0, 179.0])
def test_fit_rigid_matches_closed_form_float64(start):
    d = _rigid_data(0.0)
    R0 = fitting.rotate_about_axis(np.random.default_rng(12), d.R, start)
    assert np.allclose(degrees(R0, d.R), start)
    fit = fitting.fit_rigid(d.P, d.Q, R0)
    assert fit.R.dtype == np.float64 and fit.R.shape == (32, 3, 3) and fit.t.shape == (32, 3)
    assert np.all(np.asarray(fit.success))
    R_ref = kabsch(d.P, d.Q)
    assert degrees(fit.R, R_ref).max() < 1e-9
    t_ref = d.Q.mean(1) - np.einsum("bij,bj->bi", R_ref, d.P.mean(1))
    np.testing.assert_allclose(np.asarray(fit.t), t_ref, atol=1e-11)
    # The cost reported is the least-squares cost of the oracle's pose.
    r = np.einsum("bij,bnj->bni", R_ref, d.P) + t_ref[:, None] - d.Q
    np.testing.assert_allclose(np.asarray(fit.cost), (r**2).sum((1, 2)), rtol=1e-10)


def test_fit_rigid_default_start_is_the_closed_form():
    d = _rigid_data(0.0)
    fit = fitting.fit_rigid(d.P, d.Q)
    assert np.all(np.asarray(fit.success))
    assert np.asarray(fit.steps).max() <= 2  # already at the minimum
    assert degrees(fit.R, kabsch(d.P, d.Q)).max() < 1e-9


@pytest.mark.parametrize("solver", ["levenberg_marquardt", "gauss_newton"])
def test_fit_rigid_float32_reaches_the_float64_answer(solver):
    d = _rigid_data(0.0)
    R0 = fitting.rotate_about_axis(np.random.default_rng(13), d.R, 179.0)
    args = [np.asarray(x, np.float32) for x in (d.P, d.Q, R0)]
    fit = fitting.fit_rigid(*args, options=fitting.FitOptions(solver=solver))
    assert fit.R.dtype == np.float32 and fit.t.dtype == np.float32 and fit.cost.dtype == np.float32
    assert np.all(np.asarray(fit.success))
    assert degrees(fit.R, kabsch(d.P, d.Q)).max() < 1e-4


@pytest.mark.parametrize(
    "loss,start", [("huber", 90.0), ("huber", 179.0), ("cauchy", 90.0)], ids=str
)
def test_fit_rigid_robust_to_outliers(loss, start):
    d = _rigid_data(0.2)
    assert degrees(kabsch(d.P, d.Q), d.R).min() > 0.5  # the closed form is off everywhere
    R0 = fitting.rotate_about_axis(np.random.default_rng(14), d.R, start)
    fit = fitting.fit_rigid(d.P, d.Q, R0, options=fitting.FitOptions(loss=loss, loss_scale=0.05))
    assert np.all(np.asarray(fit.success))
    assert degrees(fit.R, d.R).max() < 0.5


def test_fit_rigid_weights_mask_points():
    d = _rigid_data(0.2)
    R0 = fitting.rotate_about_axis(np.random.default_rng(15), d.R, 90.0)
    fit = fitting.fit_rigid(d.P, d.Q, R0, weights=d.inlier.astype(np.float64))
    assert np.all(np.asarray(fit.success))
    R_ref = np.stack([kabsch(d.P[b][d.inlier[b]], d.Q[b][d.inlier[b]]) for b in range(32)])
    assert degrees(fit.R, R_ref).max() < 1e-9


@pytest.mark.parametrize("batch", [(), (1,), (3, 1, 2, 1)], ids=str)
def test_fit_rigid_batch_shapes(batch):
    n = int(np.prod(batch))
    d = fitting.synthetic_rigid_problems(np.random.default_rng(15), n, 8, 0.01)
    P, Q = d.P.reshape(batch + (8, 3)), d.Q.reshape(batch + (8, 3))
    fit = fitting.fit_rigid(P, Q, so3.identity(dtype=np.float64))  # R0 broadcast
    assert fit.R.shape == batch + (3, 3) and fit.t.shape == batch + (3,)
    assert fit.success.shape == batch and fit.cost.shape == batch and fit.steps.shape == batch
    assert degrees(fit.R, kabsch(d.P, d.Q).reshape(batch + (3, 3))).max() < 1e-9


def test_fit_vmap_and_jit_agree_with_the_batched_call(dtype):
    d = _rigid_data(0.0)
    R0 = fitting.rotate_about_axis(np.random.default_rng(16), d.R, 90.0)
    args = [np.asarray(x, dtype) for x in (d.P, d.Q, R0)]
    batched = fitting.fit_rigid(*args)
    vmapped = jax.jit(jax.vmap(fitting.fit_rigid))(*args)
    atol = 1e-6 if dtype == np.float32 else 1e-14
    np.testing.assert_allclose(np.asarray(vmapped.R), np.asarray(batched.R), atol=atol, rtol=0)
    np.testing.assert_array_equal(np.asarray(vmapped.success), np.asarray(batched.success))
    np.testing.assert_array_equal(np.asarray(vmapped.steps), np.asarray(batched.steps))


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: fitting.fit_rigid(np.zeros((5, 2)), np.zeros((5, 3))),
         r"fit_rigid: expected P of shape \(\.\.\., n, 3\), got shape \(5, 2\)"),
        (lambda: fitting.fit_rigid(np.zeros((5, 3)), np.zeros((4, 3))),
         r"fit_rigid: P and Q must have the same number of points, "
         r"got shapes \(5, 3\) and \(4, 3\)"),
        (lambda: fitting.fit_rigid(np.zeros((2, 5, 3)), np.zeros((1, 5, 3)), np.eye(4)),
         r"fit_rigid: expected R0 of shape \(\.\.\., 3, 3\), got shape \(4, 4\)"),
        (lambda: fitting.fit_rigid(np.zeros((5, 3)), np.zeros((5, 3)), weights=np.ones(4)),
         r"fit_rigid: expected weights of shape \(\.\.\., 5\), got shape \(4,\)"),
        (lambda: fitting.fit_rigid(np.zeros((2, 5, 3)), np.zeros((3, 5, 3))),
         r"fit_rigid: the batch axes do not broadcast: P \(2, 5, 3\), Q \(3, 5, 3\)"),
        (lambda: fitting.fit_rigid(np.zeros((5, 3), complex), np.zeros((5, 3))),
         r"fit_rigid: expected real input, got complex128"),
        (lambda: fitting.fit_camera_pose(np.zeros((5, 3)), np.zeros((5, 3))),
         r"fit_camera_pose: expected uv of shape \(\.\.\., n, 2\), got shape \(5, 3\)"),
        (lambda: fitting.fit_camera_pose(np.zeros((5, 3)), np.zeros((6, 2))),
         r"fit_camera_pose: X and uv must have the same number of points"),
        (lambda: fitting.FitOptions(loss="tukey"),  # pyright: ignore[reportArgumentType]
         r"FitOptions: unknown loss 'tukey'"),
        (lambda: fitting.FitOptions(solver="newton"),  # pyright: ignore[reportArgumentType]
         r"FitOptions: unknown solver 'newton'"),
    ],
    ids=["P", "count", "R0", "weights", "batch", "complex", "uv", "uv count", "loss", "solver"],
)  # fmt: skip
def test_input_errors_name_function_argument_and_shape(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def _is_rotation64(R) -> np.ndarray:
    tol = 1e-5 if R.dtype == np.float32 else 1e-12
    R = np.asarray(R, np.float64)
    gram = np.einsum("...ji,...jk->...ik", R, R)
    orthonormal = np.abs(gram - np.eye(3)).max((-1, -2)) < tol
    return orthonormal & (np.abs(np.linalg.det(R) - 1) < tol)


def test_degenerate_data_and_starts_that_are_not_rotations_never_succeed():
    """Too few points (0, 1, 2 of positive weight), collinear or coincident points do not
    determine the rotation: ``underdetermined``. A start that is not a rotation (2 I, a
    reflection, 0) is projected and reported; one off by rounding is not. Every R returned
    is a rotation. (The shapes are those of the tests above: no new compilation.)"""
    d = _rigid_data(0.0)
    P, Q = d.P.copy(), d.Q.copy()
    R0 = fitting.rotate_about_axis(np.random.default_rng(19), d.R, 90.0)
    weights = np.ones(P.shape[:2])
    weights[0], weights[1, 1:], weights[2, 2:], weights[3, 3:] = 0.0, 0.0, 0.0, 0.0
    line = np.outer(np.linspace(-2, 3, 30), [1.0, 2.0, -1.0])
    P[4], P[5] = line, np.broadcast_to([0.3, -1.0, 2.0], (30, 3))  # collinear, coincident
    Q[4:6] = np.einsum("bij,bnj->bni", d.R[4:6], P[4:6]) + d.t[4:6, None]
    flip = np.diag([1.0, 1.0, -1.0])
    R0[6], R0[7], R0[8] = 2 * d.R[6], d.R[7] @ flip, 0.0
    R0[9] = d.R[9] + 1e-7 * np.random.default_rng(20).normal(size=(3, 3))
    fit = fitting.fit_rigid(P, Q, R0, weights=weights)
    under = np.asarray(fit.result == fitting.RESULTS.underdetermined)
    invalid = np.asarray(fit.result == fitting.RESULTS.invalid_start)
    ok = np.asarray(fit.success)
    assert under.tolist() == [True] * 3 + [False] + [True] * 2 + [False] * 26
    assert invalid.tolist() == [False] * 6 + [True] * 3 + [False] * 23
    assert ok.tolist() == [False] * 3 + [True] + [False] * 5 + [True] * 23
    assert _is_rotation64(fit.R).all()
    # Three points determine it; the projected starts still reach the Kabsch optimum.
    fitted = [3, *range(6, 32)]
    R_ref = np.stack([kabsch(P[b][weights[b] > 0], Q[b][weights[b] > 0]) for b in fitted])
    assert degrees(np.asarray(fit.R)[fitted], R_ref).max() < 1e-9
    # float32, unweighted (the shapes of the float32 test above).
    P32, Q32, R32 = (np.asarray(a[4:], np.float32) for a in (P, Q, R0))
    fit = fitting.fit_rigid(np.concatenate([P32, P32[-4:]]), np.concatenate([Q32, Q32[-4:]]),
                            np.concatenate([R32, R32[-4:]]))  # fmt: skip
    assert fit.R.dtype == np.float32
    assert np.asarray(fit.result == fitting.RESULTS.underdetermined)[:2].all()
    assert np.asarray(fit.result == fitting.RESULTS.invalid_start)[2:5].all()
    assert np.asarray(fit.success).tolist() == [False] * 5 + [True] * 27
    assert _is_rotation64(fit.R).all()
    assert degrees(fit.R[2:28], R_ref[1:]).max() < 1e-4


def test_no_points_at_all_is_underdetermined_not_a_crash(dtype):
    """n = 0: nothing to solve (no compilation of the solver); the start, projected."""
    R0 = np.asarray(2 * so3.rz(0.3), dtype)
    for fit in (
        fitting.fit_rigid(np.zeros((2, 0, 3), dtype), np.zeros((2, 0, 3), dtype), R0),
        jax.jit(fitting.fit_rigid)(np.zeros((0, 3), dtype), np.zeros((0, 3), dtype)),
        fitting.fit_camera_pose(np.zeros((0, 3), dtype), np.zeros((0, 2), dtype), R0=R0),
        fitting.fit_camera_pose(np.zeros((3, 0, 3), dtype), np.zeros((3, 0, 2), dtype)),
    ):
        assert fit.R.dtype == dtype and fit.t.dtype == dtype and fit.cost.dtype == dtype
        assert np.all(np.asarray(fit.result == fitting.RESULTS.underdetermined))
        assert _is_rotation64(fit.R).all() and np.all(np.asarray(fit.t) == 0)
        assert fit.R.shape[:-2] == fit.t.shape[:-1] == fit.steps.shape == fit.cost.shape
    np.testing.assert_allclose(np.asarray(fit.R), np.broadcast_to(np.eye(3), (3, 3, 3)))


def test_collinear_points_are_underdetermined_and_elongated_ones_are_not(dtype):
    rng = np.random.default_rng(18)
    line = np.outer(rng.normal(size=20), [1.0, 2.0, -1.0])
    R = so3.rz(0.7)
    fit = fitting.fit_rigid(line.astype(dtype), (line @ np.asarray(R).T).astype(dtype))
    assert fit.result == fitting.RESULTS.underdetermined
    # A corridor 100:1:1 is well posed.
    cloud = rng.normal(size=(50, 3)) * [100.0, 1.0, 1.0]
    fit = fitting.fit_rigid(cloud.astype(dtype), (cloud @ np.asarray(R).T).astype(dtype))
    assert bool(fit.success)
    assert degrees(fit.R, R) < (1e-9 if dtype == np.float64 else 1e-3)


def test_nan_data_is_nonfinite_and_does_not_leak():
    d = _rigid_data(0.0)
    P = d.P[:4].copy()
    P[1, 3, 0] = np.nan
    fit = fitting.fit_rigid(
        P, d.Q[:4], fitting.rotate_about_axis(np.random.default_rng(1), d.R[:4], 30.0)
    )
    ok = np.asarray(fit.success)
    assert ok.tolist() == [True, False, True, True]
    assert np.asarray(fit.result == fitting.RESULTS.nonfinite).tolist() == [
        False,
        True,
        False,
        False,
    ]


def test_repeated_eager_calls_compile_nothing():
    """Compile once: a second eager call with the same shapes, dtypes and options."""
    from jax import monitoring

    compiles = []

    def listener(event: str, duration_secs: float, **kwargs: str | int) -> None:
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(event)

    monitoring.register_event_duration_secs_listener(listener)
    try:
        d = _rigid_data(0.0)
        p = fitting.synthetic_pnp_problems(np.random.default_rng(0), 8, 10)
        fx, fy, cx, cy = p.intrinsics
        xy = np.stack([(p.uv[..., 0] - cx) / fx, (p.uv[..., 1] - cy) / fy], axis=-1)
        calls = [
            lambda: fitting.fit_rigid(d.P, d.Q),
            lambda: fitting.fit_camera_pose(p.X, p.uv, fitting.pinhole, p.intrinsics),
            lambda: fitting.fit_rigid(d.P, d.Q, options=fitting.FitOptions(loss="huber")),
            lambda: fitting.solve_pnp(p.X, xy),
            lambda: fitting.solve_pnp(p.X[0], xy[0], np.ones(10)),
        ]
        counts = []
        for call in calls:
            jax.block_until_ready(call())
            before = len(compiles)
            jax.block_until_ready(call())
            counts.append(len(compiles) - before)
    finally:
        monitoring.unregister_event_duration_listener(listener)
    assert len(compiles) > 0  # the listener sees compilations at all
    assert counts == [0, 0, 0, 0, 0]


# ---------------------------------------------------------------------------
# The Lie-group solver on a residual of the user's
# ---------------------------------------------------------------------------


def _hand_eye_residual(y, args):
    """AX = XB on rotations and translations: R_A R_X = R_X R_B, R_A t_X + t_A = R_X t_B + t_X."""
    R, t = y
    RA, tA, RB, tB = args
    rotation = (RA @ R - R @ RB).reshape(RA.shape[0], 9)
    translation = RA @ t + tA - (tB @ R.T + t[None, :])
    return rotation, translation


@pytest.mark.parametrize("solver", [fitting.LieLevenbergMarquardt, fitting.LieGaussNewton])
def test_lie_solver_on_a_hand_eye_calibration(solver):
    rng = np.random.default_rng(19)
    RX, tX = random_rotations(1, seed=20)[0], rng.normal(size=3)
    RA = random_rotations(6, seed=21)
    tA = rng.normal(size=(6, 3))
    RB = np.swapaxes(RX, -1, -2) @ RA @ RX
    tB = (np.einsum("bij,j->bi", RA, tX) + tA - tX) @ RX  # R_X^T (R_A t_X + t_A - t_X)
    y0 = (jnp.asarray(so3.exp(jnp.array([0.3, -0.2, 0.5])) @ RX), jnp.zeros(3))
    args = tuple(jnp.asarray(a) for a in (RA, tA, RB, tB))
    sol = optx.least_squares(_hand_eye_residual, solver(1e-12, 1e-12), y0, args, throw=False)
    assert sol.result == optx.RESULTS.successful
    assert rotation_angle_error(np.asarray(sol.value[0]), RX) < 1e-10
    np.testing.assert_allclose(np.asarray(sol.value[1]), tX, atol=1e-10)


def test_custom_camera_model_is_differentiated_by_jax():
    """A radial distortion model written here: its Jacobian comes from jax.jacfwd."""

    class Distorted(eqx.Module):
        def __call__(self, P, camera):
            xy = P[..., :2] / P[..., 2:3]
            r2 = jnp.sum(xy * xy, axis=-1, keepdims=True)
            return camera[0] * xy * (1 + camera[1] * r2) + jnp.broadcast_to(camera[2:], xy.shape)

    model = Distorted()
    camera = jnp.asarray([500.0, -0.1, 320.0, 240.0])
    d = fitting.synthetic_pnp_problems(np.random.default_rng(22), 16, 15, noise_px=0.0)
    P_cam = np.einsum("bij,bnj->bni", d.R, d.X) + d.t[:, None]
    uv = np.asarray(model(jnp.asarray(P_cam), camera))
    R0, t0 = fitting.start_about_centroid(np.random.default_rng(23), d.X, d.R, d.t, 30.0)
    fit = fitting.fit_camera_pose(d.X, uv, model, camera, R0, t0)
    assert np.all(np.asarray(fit.success))
    assert degrees(fit.R, d.R).max() < 1e-8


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
    return fitting.synthetic_pnp_problems(np.random.default_rng(21), 100, 12, 1.0, tuple(K))


def test_fit_camera_pose_from_90_degrees():
    d = _pnp_data()
    R0, t0 = fitting.start_about_centroid(np.random.default_rng(22), d.X, d.R, d.t, 90.0)
    fit = fitting.fit_camera_pose(d.X, d.uv, fitting.pinhole, K, R0, t0)
    assert np.all(np.asarray(fit.success))
    ref = [_scipy_pnp(d.X[b], d.uv[b], d.R[b], d.t[b]) for b in range(100)]
    R_ref, t_ref = np.stack([r[0] for r in ref]), np.stack([r[1] for r in ref])
    cost_ref = np.array([r[2] for r in ref])
    # scipy itself stops ~1e-7 deg from the minimum here (the rotation-translation
    # coupling of a narrow field of view): compare poses to 1e-6 deg, costs to 1e-12.
    assert np.all(np.asarray(fit.cost) <= cost_ref * (1 + 1e-12))
    assert degrees(fit.R, R_ref).max() < 1e-6
    np.testing.assert_allclose(np.asarray(fit.t), t_ref, atol=1e-7)
    assert degrees(fit.R, d.R).max() < 5.0  # and near the truth (1 px noise)


def test_fit_camera_pose_float32():
    d = _pnp_data()
    R0, t0 = fitting.start_about_centroid(np.random.default_rng(23), d.X, d.R, d.t, 90.0)
    X, uv, R0, t0 = (np.asarray(a[:20], np.float32) for a in (d.X, d.uv, R0, t0))
    fit = fitting.fit_camera_pose(X, uv, fitting.pinhole, K.astype(np.float32), R0, t0)
    assert fit.R.dtype == np.float32
    assert np.all(np.asarray(fit.success))
    ref = np.stack([_scipy_pnp(d.X[b], d.uv[b], d.R[b], d.t[b])[0] for b in range(20)])
    assert degrees(fit.R, ref).max() < 1e-4


def test_fit_camera_pose_hopeless_start_is_reported():
    """Every point behind the camera at the start: no wrong answer may claim success."""
    d = _pnp_data()
    R0, _ = fitting.start_about_centroid(np.random.default_rng(24), d.X, d.R, d.t, 179.0)
    c = d.X.mean(1)
    t0 = -(np.einsum("bij,bj->bi", d.R, c) + d.t) - np.einsum("bij,bj->bi", R0, c)
    assert np.all((np.einsum("bij,bnj->bni", R0, d.X) + t0[:, None])[..., 2] < 0)
    fit = fitting.fit_camera_pose(d.X, d.uv, fitting.pinhole, K, R0, t0)
    ok = np.asarray(fit.success)
    wrong = degrees(fit.R, d.R) > 5.0
    assert wrong.sum() > 50  # the start really is hopeless for most problems
    assert not np.any(ok & wrong)


def test_pnp_degenerate_data_and_bad_starts_never_succeed():
    """Fewer than 4 points of positive weight (0 to 3: P3P has up to four poses) or
    collinear world points: ``underdetermined``; a start that is not a rotation is
    projected and reported. Noise-free, so the determined problems recover the truth."""
    d = fitting.synthetic_pnp_problems(np.random.default_rng(25), 9, 12, 0.0, tuple(K))
    X, uv = d.X.copy(), d.uv.copy()
    R0, t0 = fitting.start_about_centroid(np.random.default_rng(26), d.X, d.R, d.t, 20.0)
    weights = np.arange(12)[None, :] < np.array([0, 1, 2, 3, 4, 12, 12, 12, 12])[:, None]
    # Problem 5: world points on a line in front of the camera.
    cam = np.linspace(-0.8, 0.8, 12)[:, None] * [1.0, 0.5, 0.0] + [0.0, 0.0, 5.0]
    X[5] = (cam - d.t[5]) @ d.R[5]
    uv[5] = cam[:, :2] / cam[:, 2:] * K[:2] + K[2:]
    R0[6], R0[7] = 2 * R0[6], R0[7] @ np.diag([1.0, 1.0, -1.0])
    fit = fitting.fit_camera_pose(X, uv, fitting.pinhole, K, R0, t0, weights=weights.astype(float))
    under = np.asarray(fit.result == fitting.RESULTS.underdetermined)
    invalid = np.asarray(fit.result == fitting.RESULTS.invalid_start)
    assert under.tolist() == [True] * 4 + [False, True] + [False] * 3
    assert invalid.tolist() == [False] * 6 + [True, True, False]
    ok = np.asarray(fit.success)
    assert ok.tolist() == [False] * 4 + [True, False, False, False, True]
    assert _is_rotation64(fit.R).all()
    assert degrees(fit.R[ok], d.R[ok]).max() < 1e-8


def test_bal_cameras_recovered():
    gtsam = pytest.importorskip("gtsam")
    bal = fitting.load_bal(gtsam.findExampleDataFile("dubrovnik-3-7-pre"))
    p = fitting.bal_pose_problems(bal)
    assert p.X.shape[0] == 3
    R0, t0 = fitting.start_about_centroid(np.random.default_rng(31), p.X, p.R, p.t, 60.0)

    def one(X, uv, weights, camera, R0, t0):
        return fitting.fit_camera_pose(X, uv, fitting.bal_project, camera, R0, t0, weights=weights)

    fit = jax.vmap(one)(p.X, p.uv, p.weights, p.camera, R0, t0)
    assert np.all(np.asarray(fit.success))
    assert degrees(fit.R, p.R).max() < 2.0
    # The fit explains the observations at least as well as the file's poses
    # (reprojection cost computed here in NumPy with the BAL model).
    for c in range(3):
        m = p.weights[c] > 0
        Pc = p.X[c][m] @ p.R[c].T + p.t[c]
        q = -Pc[:, :2] / Pc[:, 2:]
        r2 = (q**2).sum(1, keepdims=True)
        f, k1, k2 = p.camera[c]
        file_cost = ((f * (1 + k1 * r2 + k2 * r2**2) * q - p.uv[c][m]) ** 2).sum()
        assert float(fit.cost[c]) <= file_cost


def test_load_bal_errors_name_the_file(tmp_path):
    path = tmp_path / "bad.txt"
    path.write_text("2 3 1\n0 0 1.0 2.0\n")
    with pytest.raises(ValueError, match=r"bad.txt: the header announces 2 cameras"):
        fitting.load_bal(path)
    path.write_text("2 x 1\n")
    with pytest.raises(ValueError, match=r"bad.txt: not a BAL file"):
        fitting.load_bal(path)


# ---------------------------------------------------------------------------
# The unrolled Cholesky solver
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 6, 16, 20])
def test_dense_cholesky_against_numpy(k, dtype):
    import lineax as lx

    from so3jax.fitting._cholesky import DenseCholesky

    rng = np.random.default_rng(k)
    A = rng.normal(size=(k + 3, k))
    H = A.T @ A + 0.1 * np.eye(k)
    b = rng.normal(size=k)
    op = lx.MatrixLinearOperator(jnp.asarray(H, dtype), lx.positive_semidefinite_tag)
    solve = jax.jit(lambda op, b: lx.linear_solve(op, b, DenseCholesky()).value)
    x = solve(op, jnp.asarray(b, dtype))
    assert x.dtype == dtype
    rtol = 1e-10 if dtype == np.float64 else 1e-3
    np.testing.assert_allclose(np.asarray(x, np.float64), np.linalg.solve(H, b), rtol=rtol)


def test_dense_cholesky_indefinite_gives_nan_not_a_wrong_answer():
    import lineax as lx

    from so3jax.fitting._cholesky import DenseCholesky

    H = jnp.diag(jnp.array([1.0, -1.0, 2.0]))
    op = lx.MatrixLinearOperator(H, lx.positive_semidefinite_tag)
    x = lx.linear_solve(op, jnp.ones(3), DenseCholesky(), throw=False).value
    assert np.isnan(np.asarray(x)).any()


def test_large_batch_finishes():
    """A vmapped solve of 6000 problems: XLA's CPU runtime (jaxlib 0.10) deadlocked on
    batched LAPACK calls inside the solver loop at this size; the unrolled Cholesky
    keeps LAPACK out of the loop."""
    import subprocess
    import sys

    code = (
        "import jax, numpy as np\n"
        "from so3jax import fitting\n"
        "d = fitting.synthetic_pnp_problems(np.random.default_rng(0), 6000, 12)\n"
        "fit = fitting.fit_camera_pose(d.X.astype(np.float32), d.uv.astype(np.float32),\n"
        "    fitting.pinhole, d.intrinsics.astype(np.float32), d.R.astype(np.float32),\n"
        "    d.t.astype(np.float32))\n"
        "print(float(np.mean(fit.success)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert float(out.stdout.strip()) == 1.0
