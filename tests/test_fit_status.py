"""Converged is not success: the closed-form default start of ``fit_camera_pose``, the
local-minimum certificate and the residual test of ``FitOptions.noise``.

Oracles: the ground truth of synthetic problems (rotation error against it), OpenCV's
SQPnP where installed, and the chi-squared median of Gaussian residuals."""

from __future__ import annotations

import numpy as np
import pytest

from so3jax import fitting
from so3jax.fitting._status import CHI2_MEDIAN, robust_sigma

from helpers import rotation_angle_error

K = np.array([500.0, 500.0, 320.0, 240.0])

pytestmark = pytest.mark.usefixtures("standard_promotion")


def degrees(R1, R2) -> np.ndarray:
    return np.degrees(rotation_angle_error(np.asarray(R1, np.float64), np.asarray(R2, np.float64)))


def test_chi2_medians_against_scipy():
    from scipy.stats import chi2

    for d, m in CHI2_MEDIAN.items():
        assert m == pytest.approx(chi2.median(d), rel=1e-15)


def test_robust_sigma_recovers_the_noise_level_with_outliers():
    rng = np.random.default_rng(0)
    r = rng.normal(scale=0.7, size=(20000, 2))
    r[:6000] = rng.uniform(-300, 300, size=(6000, 2))  # 30% gross outliers
    weights = np.ones(20000)
    clean = float(robust_sigma(np.asarray(r[6000:]), weights[6000:]))
    assert clean == pytest.approx(0.7, rel=0.03)
    # Outliers move the median up, but by a bounded factor (a 30% share: about 1.5).
    assert 0.7 < float(robust_sigma(np.asarray(r), weights)) < 3 * 0.7
    masked = weights.copy()
    masked[:6000] = 0.0
    assert float(robust_sigma(np.asarray(r), masked)) == pytest.approx(clean, rel=1e-12)
    assert np.isnan(float(robust_sigma(np.asarray(r), 0 * weights)))


@pytest.mark.parametrize("n", [6, 8])
def test_default_start_never_reports_a_wrong_success(n, dtype):
    """From the default start (no R0, t0): 1000 problems of 6 and 8 points at 1 px noise;
    a success more than 5 degrees from the truth would be a wrong success."""
    d = fitting.synthetic_pnp_problems(np.random.default_rng(10 + n), 1000, n, 1.0, tuple(K))
    X, uv = (np.asarray(a, dtype) for a in (d.X, d.uv))
    fit = fitting.fit_camera_pose(X, uv, fitting.pinhole, K.astype(dtype))
    err = degrees(fit.R, d.R)
    ok = np.asarray(fit.success)
    assert not np.any(ok & (err > 5.0)), np.sort(err[ok])[-5:]
    assert ok.mean() > 0.99
    assert np.all(np.asarray(fit.converged)[ok])


def test_default_start_is_as_good_as_opencv_sqpnp():
    cv2 = pytest.importorskip("cv2")
    d = fitting.synthetic_pnp_problems(np.random.default_rng(3), 300, 6, 1.0, tuple(K))
    fit = fitting.fit_camera_pose(d.X, d.uv, fitting.pinhole, K)
    K3 = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])
    ref = []
    for b in range(300):
        _, rvec, _ = cv2.solvePnP(d.X[b], d.uv[b], K3, None, flags=cv2.SOLVEPNP_SQPNP)
        ref.append(cv2.Rodrigues(rvec)[0])
    err, err_cv = degrees(fit.R, d.R), degrees(np.stack(ref), d.R)
    # The refined reprojection optimum is at least as close as SQPnP's object-space one
    # on all but a few problems, and never far off where SQPnP is right.
    assert np.sum(err > err_cv + 0.5) <= 3
    assert not np.any((err_cv < 1.0) & (err > 5.0))


def test_local_minimum_from_a_bad_start_is_reported():
    """Starts 150-179 degrees off on 6-point problems: the fits that converge to another
    minimum are ``local_minimum``; no success is far from the truth, and the successes
    are the global answer (the one the default start finds)."""
    d = fitting.synthetic_pnp_problems(np.random.default_rng(4), 400, 6, 1.0, tuple(K))
    rng = np.random.default_rng(5)
    R0, t0 = fitting.start_about_centroid(rng, d.X, d.R, d.t, 165.0)
    fit = fitting.fit_camera_pose(d.X, d.uv, fitting.pinhole, K, R0, t0)
    best = fitting.fit_camera_pose(d.X, d.uv, fitting.pinhole, K)
    err = degrees(fit.R, d.R)
    ok = np.asarray(fit.success)
    local = np.asarray(fit.result == fitting.RESULTS.local_minimum)
    assert local.sum() >= 5  # the starts really do fall into other minima
    assert not np.any(ok & (err > 5.0))
    assert np.all(np.asarray(fit.converged)[local])
    assert np.all(np.asarray(fit.cost)[local] > np.asarray(best.cost)[local])
    assert degrees(fit.R[ok], best.R[ok]).max() < 1e-6


def test_noise_level_given_flags_fits_that_do_not_explain_the_data(dtype):
    """Least squares on 40% outliers ends at a pose that fits nobody: with the noise
    level given, a converged one is ``residual_too_large``; the clean problems still succeed,
    and so do the contaminated ones with their outliers masked."""
    d = fitting.synthetic_pnp_problems(np.random.default_rng(6), 40, 50, 1.0, tuple(K))
    uv = d.uv.copy()
    rng = np.random.default_rng(7)
    uv[20:, :20] = rng.uniform([0, 0], [640, 480], size=(20, 20, 2))
    X, uv, K_ = np.asarray(d.X, dtype), np.asarray(uv, dtype), K.astype(dtype)
    fit = fitting.fit_camera_pose(X, uv, fitting.pinhole, K_, options=fitting.FitOptions(noise=1.0))
    too_large = np.asarray(fit.result == fitting.RESULTS.residual_too_large)
    assert np.all(np.asarray(fit.success)[:20])
    # Pulled by the outliers, many never converge; those that do are flagged.
    converged = np.asarray(fit.converged)[20:]
    assert not np.any(np.asarray(fit.success)[20:])
    assert converged.sum() >= 3
    assert np.array_equal(too_large[20:], converged)
    # With the outliers masked out (as RANSAC's inlier mask does) the same data pass.
    inlier = np.ones((40, 50), dtype)
    inlier[20:, :20] = 0
    fit = fitting.fit_camera_pose(
        X, uv, fitting.pinhole, K_, weights=inlier, options=fitting.FitOptions(noise=1.0)
    )
    assert np.all(np.asarray(fit.success))
    assert degrees(fit.R, d.R).max() < 2.0


def test_fit_rigid_noise_test_and_certificate():
    rng = np.random.default_rng(8)
    d = fitting.synthetic_rigid_problems(rng, 20, 30, noise=0.01)
    Q = d.Q.copy()
    Q[10:, :12] += rng.normal(scale=5.0, size=(10, 12, 3))
    fit = fitting.fit_rigid(d.P, Q, options=fitting.FitOptions(noise=0.01))
    assert np.all(np.asarray(fit.success)[:10])
    assert np.all(np.asarray(fit.result == fitting.RESULTS.residual_too_large)[10:])
    # From starts near 180 degrees LM still finds the global answer: no false alarm.
    R0, t0 = fitting.start_about_centroid(rng, d.P, d.R, d.t, 179.0)
    fit = fitting.fit_rigid(d.P, d.Q, R0, t0)
    assert np.all(np.asarray(fit.success))


def test_noise_option_is_checked():
    with pytest.raises(ValueError, match="noise must be positive"):
        fitting.FitOptions(noise=0.0)
