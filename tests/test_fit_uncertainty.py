"""The predicted rotation error of a pose fit and ``FitOptions.max_rotation_error``.

Oracles: the covariance (J^T J)^{-1} of a Jacobian taken by central differences in
numpy (float64, scipy's rotation vectors for the retraction), the spread of repeated
fits under fresh noise, the ground truth of synthetic problems, and OpenCV's IPPE
(both poses of a planar target) where installed."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from so3jax import fitting
from so3jax.fitting._status import UNCERTAINTY_FACTOR, _chi2_lower_quantile, rotation_variance

from helpers import rotation_angle_error

K = np.array([500.0, 500.0, 320.0, 240.0])
TOLERANCE = math.radians(5.0)

pytestmark = pytest.mark.usefixtures("standard_promotion")


def degrees(R1, R2) -> np.ndarray:
    return np.degrees(rotation_angle_error(np.asarray(R1, np.float64), np.asarray(R2, np.float64)))


def planar_problems(rng: np.random.Generator, batch: int, n: int):
    d = fitting.synthetic_planar_pnp_problems(rng, batch, n, 1.0, tuple(K))
    return d.X, d.uv, d.R, d.t


def _reprojection(R, t, X, uv):
    P = X @ R.T + t
    return (P[:, :2] / P[:, 2:] * K[:2] + K[2:] - uv).ravel()


def _rigid(R, t, P, Q):
    return (P @ R.T + t - Q).ravel()


def _finite_difference_covariance(residual, R, t, *data) -> np.ndarray:
    """(J^T J)^{-1} of the residual in the chart (w, t) -> (exp(w) R, t + dt)."""
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    h = 1e-6
    columns = []
    for k in range(6):
        d = np.zeros(6)
        d[k] = h

        def at(delta):
            return residual(Rotation.from_rotvec(delta[:3]).as_matrix() @ R, t + delta[3:], *data)

        columns.append((at(d) - at(-d)) / (2 * h))
    J = np.stack(columns, axis=-1)
    return np.linalg.inv(J.T @ J)


def test_rotation_variance_is_the_trace_of_the_inverse_block():
    rng = np.random.default_rng(0)
    for _ in range(20):
        # Rows in different units (pixels per radian, per metre), as in a camera fit.
        A = np.array([1e3, 1e3, 1e3, 1, 1, 1])[:, None] * rng.normal(size=(6, 8))
        H = A @ A.T
        expected = np.trace(np.linalg.inv(H)[:3, :3])
        assert float(rotation_variance(H)) == pytest.approx(expected, rel=1e-9)
    A = rng.normal(size=(6, 5))  # rank 5: rounding leaves a pivot of eps or none
    assert not float(rotation_variance(A @ A.T)) < 1e8
    singular = np.diag([1.0, 1.0, 0.0, 1.0, 1.0, 1.0])
    assert float(rotation_variance(singular)) == np.inf
    nan = np.eye(6)
    nan[0, 0] = np.nan
    assert np.isnan(float(rotation_variance(nan)))


def test_chi2_lower_quantile_is_a_lower_bound_close_for_many_points():
    from scipy.stats import chi2

    k = np.arange(2, 400, dtype=np.float64)
    approx = np.asarray(_chi2_lower_quantile(k))
    exact = chi2.ppf(0.01, k)
    assert np.all(approx <= exact)
    assert np.all(approx[k >= 14] >= 0.99 * exact[k >= 14])


def test_camera_rotation_error_is_the_finite_difference_covariance():
    d = fitting.synthetic_pnp_problems(np.random.default_rng(3), 4, 8, 1.0, tuple(K))
    for noise in (1.0, None):
        fit = fitting.fit_camera_pose(
            d.X, d.uv, fitting.pinhole, K, options=fitting.FitOptions(noise=noise)
        )
        for i in range(4):
            C = _finite_difference_covariance(_reprojection, fit.R[i], fit.t[i], d.X[i], d.uv[i])
            r = _reprojection(np.asarray(fit.R[i]), np.asarray(fit.t[i]), d.X[i], d.uv[i])
            sigma_sq = 1.0 if noise else r @ r / (r.size - 6)
            expected = math.sqrt(sigma_sq * np.trace(C[:3, :3]))
            assert float(fit.rotation_error[i]) == pytest.approx(expected, rel=1e-5)


def test_rigid_rotation_error_is_the_finite_difference_covariance():
    rng = np.random.default_rng(4)
    P = rng.normal(size=(12, 3)) * np.array([3.0, 1.0, 0.3])
    R = Rotation.random(random_state=rng).as_matrix()
    Q = P @ R.T + np.array([1.0, 2.0, 3.0]) + rng.normal(scale=0.05, size=(12, 3))
    fit = fitting.fit_rigid(P, Q, options=fitting.FitOptions(noise=0.05))
    C = _finite_difference_covariance(_rigid, fit.R, fit.t, P, Q)
    expected = 0.05 * math.sqrt(np.trace(C[:3, :3]))
    assert float(fit.rotation_error) == pytest.approx(expected, rel=1e-5)


def test_rotation_error_predicts_the_spread_of_repeated_fits(dtype):
    """One camera and 10 points, 400 fresh draws of 1 px noise: the RMS of the actual
    rotation errors is the predicted one (a chi-distributed mean: within 12%)."""
    rng = np.random.default_rng(5)
    d = fitting.synthetic_pnp_problems(rng, 1, 10, 0.0, tuple(K))
    uv = d.uv + rng.normal(size=(400,) + d.uv.shape[1:])
    X = np.broadcast_to(d.X, uv.shape[:-1] + (3,))
    fit = fitting.fit_camera_pose(
        X.astype(dtype), uv.astype(dtype), fitting.pinhole, K.astype(dtype),
        options=fitting.FitOptions(noise=1.0),
    )  # fmt: skip
    assert np.all(np.asarray(fit.converged))
    actual = np.sqrt(np.mean(np.radians(degrees(fit.R, d.R[0])) ** 2))
    predicted = np.sqrt(np.mean(np.asarray(fit.rotation_error, np.float64) ** 2))
    assert actual == pytest.approx(predicted, rel=0.12)


@pytest.mark.parametrize("n", [4, 20])
def test_max_rotation_error_leaves_no_wrong_success_on_planar_targets(n):
    """Coplanar points at 1 px noise fix the pose loosely (4 points: 40% of the fits are
    more than 5 degrees off). With the tolerance, none of those is a success; without
    it many are (the test is not vacuous), and well-determined fits still succeed."""
    X, uv, R, _ = planar_problems(np.random.default_rng(40 + n), 1000, n)
    noise_only = fitting.FitOptions(noise=1.0)
    plain = fitting.fit_camera_pose(X, uv, fitting.pinhole, K, options=noise_only)
    options = fitting.FitOptions(noise=1.0, max_rotation_error=TOLERANCE)
    fit = fitting.fit_camera_pose(X, uv, fitting.pinhole, K, options=options)
    err = degrees(fit.R, R)
    ok = np.asarray(fit.success)
    assert not np.any(ok & (err > 5.0)), np.sort(err[ok])[-5:]
    if n < 20:
        assert np.mean(np.asarray(plain.success) & (degrees(plain.R, R) > 5.0)) > 0.1
    else:
        assert ok.mean() > 0.5
    # Without the noise stated, its estimate rests on 2n - 6 degrees of freedom: the test
    # takes its 99% upper bound, and stays free of wrong successes.
    estimated = fitting.FitOptions(max_rotation_error=TOLERANCE)
    unknown = fitting.fit_camera_pose(X, uv, fitting.pinhole, K, options=estimated)
    assert not np.any(np.asarray(unknown.success) & (degrees(unknown.R, R) > 5.0))
    flagged = np.asarray(fit.result == fitting.RESULTS.poorly_determined)
    # Every fit that is not a success here is one the tolerance rejected.
    assert np.array_equal(flagged | ok, np.asarray(plain.success))
    # Those rejected on their own uncertainty: 4 predicted RMS errors above 5 degrees.
    alone = UNCERTAINTY_FACTOR * np.asarray(fit.rotation_error) > TOLERANCE
    assert np.all(flagged[alone & np.asarray(plain.success)])


def test_a_rival_pose_of_a_planar_target_makes_the_fit_poorly_determined():
    """IPPE (OpenCV) gives both poses of a planar target. Where the second costs less
    than the first plus (4 sigma)^2 and is more than 5 degrees away, the data cannot
    tell them apart: never a success."""
    cv2 = pytest.importorskip("cv2")
    X, uv, R, _ = planar_problems(np.random.default_rng(7), 300, 4)
    options = fitting.FitOptions(noise=1.0, max_rotation_error=TOLERANCE)
    fit = fitting.fit_camera_pose(X, uv, fitting.pinhole, K, options=options)
    camera = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1]])
    ambiguous = 0
    for i in range(X.shape[0]):
        count, rvecs, tvecs, errors = cv2.solvePnPGeneric(
            X[i], uv[i], camera, None, flags=cv2.SOLVEPNP_IPPE
        )
        if count < 2:
            continue
        poses = [
            (Rotation.from_rotvec(np.ravel(r)).as_matrix(), np.ravel(tv))
            for r, tv in zip(rvecs, tvecs, strict=True)
        ]
        costs = [float(np.sum(_reprojection(Ri, ti, X[i], uv[i]) ** 2)) for Ri, ti in poses]
        apart = degrees(poses[0][0], poses[1][0]) > 5.0
        if apart and abs(costs[1] - costs[0]) < UNCERTAINTY_FACTOR**2 - 1.0:
            ambiguous += 1
            assert not bool(fit.success[i]), (i, costs)
    assert ambiguous > 10


def test_max_rotation_error_option_is_checked():
    with pytest.raises(ValueError, match="max_rotation_error must be positive"):
        fitting.FitOptions(max_rotation_error=0.0)
    with pytest.raises(ValueError, match="max_rotation_error must be positive"):
        fitting.FitOptions(max_rotation_error=-1.0)
    with pytest.raises(ValueError, match="max_rotation_error must be positive"):
        fitting.FitOptions(max_rotation_error=float("nan"))
    with pytest.raises(ValueError, match="FitOptions: noise must be a number or None"):
        fitting.FitOptions(noise="1 px")


def test_numpy_scalars_in_static_options_are_floats():
    # np.radians gives a NumPy scalar: as a static field equinox would warn that an
    # array is static, and it would hash apart from the equal float.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        given = fitting.FitOptions(noise=np.float32(1.0), max_rotation_error=np.radians(5.0))
    assert type(given.noise) is float and type(given.max_rotation_error) is float
    plain = fitting.FitOptions(noise=1.0, max_rotation_error=math.radians(5.0))
    assert given == plain and hash(given) == hash(plain)
