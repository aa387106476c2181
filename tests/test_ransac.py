"""P3P (Lambda Twist) and batched RANSAC for camera poses and rigid 3D-3D alignment.

Oracles: the poses that generated the data (noise-free for P3P), OpenCV's P3P solution
counts, and the known inlier masks. Each test is one or two compiled calls over a batch.
"""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from so3jax.fitting import RESULTS, FitOptions
from so3jax.fitting._data import (
    synthetic_planar_pnp_problems,
    synthetic_pnp_problems,
    synthetic_rigid_problems,
)
from so3jax.fitting._p3p import p3p
from so3jax.fitting._ransac import ransac_camera_pose, ransac_rigid
from so3jax.fitting._status import UNCERTAINTY_FACTOR

SEED = 20261216
K = np.array([500.0, 500.0, 320.0, 240.0])


def _angle_deg(R1: ArrayLike, R2: ArrayLike) -> np.ndarray:
    """Rotation angle of R1^T R2 in degrees (scipy, float64)."""
    rel = np.swapaxes(np.asarray(R1, np.float64), -1, -2) @ np.asarray(R2, np.float64)
    return np.degrees(Rotation.from_matrix(rel.reshape(-1, 3, 3)).magnitude()).reshape(
        rel.shape[:-2]
    )


# ---------------------------------------------------------------------------
# P3P
# ---------------------------------------------------------------------------


def _triangles(rng: np.random.Generator, count: int, kind: str):
    """Noise-free P3P problems: camera points of a kind, a Haar-random world pose."""
    if kind == "generic":
        P = rng.uniform([-1, -1, 4], [1, 1, 6], size=(count, 3, 3))
    elif kind == "on_axis":  # one point within 1e-9 of the optical axis
        P = rng.uniform([-1, -1, 4], [1, 1, 6], size=(count, 3, 3))
        P[:, 0, :2] = 1e-9 * rng.normal(size=(count, 2))
    elif kind == "wide":  # rays up to 80 degrees off the axis
        P = rng.uniform([-5, -5, 0.5], [5, 5, 2], size=(count, 3, 3))
    elif kind == "narrow":  # a field of view of about 0.2 degrees
        P = rng.uniform([-0.01, -0.01, 4], [0.01, 0.01, 6], size=(count, 3, 3))
    elif kind == "nearly_collinear":  # 1e-2 off a line of length ~1
        d = rng.normal(size=(count, 1, 3))
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        s = rng.uniform(-0.5, 0.5, size=(count, 3, 1))
        P = np.array([0.0, 0, 5]) + s * d + 1e-2 * rng.normal(size=(count, 3, 3))
    else:
        raise AssertionError(kind)
    R = Rotation.random(count, rng=rng).as_matrix()
    t = rng.normal(size=(count, 3))
    X = np.einsum("nji,nkj->nki", R, P - t[:, None, :])
    return X, P[..., :2] / P[..., 2:], R, t


KINDS = {"generic": 997, "on_axis": 300, "wide": 300, "narrow": 300, "nearly_collinear": 300}
# Appended to the batch (one compiled call per dtype): collinear, coincident, NaN.
DEGENERATE = np.array(
    [
        [[0.0, 0, 4], [1, 1, 5], [2, 2, 6]],
        [[0.0, 0, 4], [0, 0, 4], [1, 0, 5]],
        [[0.0, 0, 4], [1, 0, 5], [np.nan, 0, 6]],
    ]
)


@functools.cache
def _p3p_batch():
    """2200 problems: each kind of KINDS, then DEGENERATE (float64, the true poses)."""
    rng = np.random.default_rng(SEED)
    data = [_triangles(rng, n, kind) for kind, n in KINDS.items()]
    X, xy, R, t = (np.concatenate(parts) for parts in zip(*data, strict=True))
    bad_xy = np.nan_to_num(DEGENERATE[..., :2] / DEGENERATE[..., 2:])
    X, xy = np.concatenate([X, DEGENERATE]), np.concatenate([xy, bad_xy])
    return X, xy, R, t


@functools.cache
def _p3p_solutions(dtype) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    X, xy, _, _ = _p3p_batch()
    Rs, ts, valid = p3p(X.astype(dtype), xy.astype(dtype))
    assert Rs.dtype == dtype and ts.dtype == dtype and valid.dtype == bool
    return np.asarray(Rs, np.float64), np.asarray(ts, np.float64), np.asarray(valid)


def test_p3p_finds_the_true_pose(dtype):
    _, _, R, t = _p3p_batch()
    Rs, ts, valid = _p3p_solutions(dtype)
    assert Rs.shape == (2200, 4, 3, 3) and ts.shape == (2200, 4, 3)
    assert np.isfinite(Rs).all() and np.isfinite(ts).all()
    # Valid slots are rotations; invalid ones hold the identity and zero.
    eye = np.eye(3)
    gram = np.abs(np.swapaxes(Rs, -1, -2) @ Rs - eye).max((-2, -1))
    assert (gram[valid] < 100 * np.finfo(dtype).eps).all()
    assert (np.linalg.det(Rs[valid]) > 0).all()
    assert (Rs[~valid] == eye).all() and (ts[~valid] == 0).all()
    # Collinear or coincident world points, NaN: no solution.
    assert not valid[-len(DEGENERATE) :].any()

    count = len(R)
    err = np.maximum(
        np.abs(Rs[:count] - R[:, None]).max((-2, -1)),
        np.abs(ts[:count] - t[:, None]).max(-1) / np.maximum(1, np.abs(t).max(-1))[:, None],
    )
    best = np.where(valid[:count], err, np.inf).min(-1)
    bounds = np.cumsum([0] + list(KINDS.values()))
    by_kind = {kind: best[bounds[i] : bounds[i + 1]] for i, kind in enumerate(KINDS)}
    if dtype == np.float64:
        # (kind, tolerance, fraction allowed above it): near-degenerate ones lose digits.
        limits = [("generic", 1e-9, 0.0), ("on_axis", 1e-9, 0.0), ("wide", 1e-9, 0.0),
                  ("narrow", 1e-9, 0.01), ("nearly_collinear", 1e-9, 0.01)]  # fmt: skip
    else:
        # float32 loses the pose of most narrow views and about half of the nearly
        # collinear triangles (the cubic's coefficients cancel): documented, pinned here.
        limits = [("generic", 1e-4, 0.03), ("on_axis", 1e-4, 0.03), ("wide", 1e-4, 0.02),
                  ("generic", 1e-2, 0.01), ("narrow", 0.05, 0.6),
                  ("nearly_collinear", 1e-2, 0.6)]  # fmt: skip
    for kind, tol, allowed in limits:
        share = np.mean(by_kind[kind] > tol)
        assert share <= allowed, (kind, tol, share)


def test_p3p_solution_count_matches_opencv():
    cv2 = pytest.importorskip("cv2")
    X, xy, _, _ = _p3p_batch()
    wide = slice(
        KINDS["generic"] + KINDS["on_axis"], -KINDS["narrow"] - KINDS["nearly_collinear"] - 3
    )
    _, _, valid = _p3p_solutions(np.dtype(np.float64))
    mine = valid[wide].sum(-1)
    theirs = np.array(
        [cv2.solveP3P(x, u, np.eye(3), None, flags=cv2.SOLVEPNP_P3P)[0]
         for x, u in zip(X[wide], xy[wide], strict=True)]
    )  # fmt: skip
    assert len(mine) == KINDS["wide"] and set(np.unique(theirs)) >= {1, 2}
    assert np.mean(mine == theirs) >= 0.98


def test_p3p_shapes_and_errors():
    X, xy, _, _ = _p3p_batch()
    # Broadcast batch axes (flattened to the 2200 problems of the cached compilation).
    R, t, valid = p3p(X.reshape(2, 1100, 3, 3), xy[:1100])
    assert R.shape == (2, 1100, 4, 3, 3) and t.shape == (2, 1100, 4, 3)
    assert valid.shape == (2, 1100, 4)
    with pytest.raises(ValueError, match=r"p3p.*X.*\(\.\.\., 3, 3\).*\(4, 3\)"):
        p3p(np.zeros((4, 3)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"p3p.*xy.*\(\.\.\., 3, 2\)"):
        p3p(np.zeros((3, 3)), np.zeros((3, 3)))


# ---------------------------------------------------------------------------
# RANSAC
# ---------------------------------------------------------------------------


def _pnp_with_outliers(batch: int, n: int, outlier_fraction: float, seed: int):
    """synthetic_pnp_problems at 1 px noise, a fraction of the matches replaced by
    random pixels of the 640 x 480 image."""
    rng = np.random.default_rng(seed)
    d = synthetic_pnp_problems(rng, batch, n, noise_px=1.0)
    uv = d.uv.copy()
    inlier = np.ones((batch, n), bool)
    m = int(round(outlier_fraction * n))
    for b in range(batch):
        idx = rng.choice(n, m, replace=False)
        inlier[b, idx] = False
        uv[b, idx] = rng.uniform([0, 0], [640, 480], size=(m, 2))
    return d, uv, inlier


def _precision_recall(found: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    hits = np.sum(found & truth, axis=-1)
    return hits / np.maximum(found.sum(-1), 1), hits / np.maximum(truth.sum(-1), 1)


def test_ransac_camera_pose_with_half_outliers():
    d, uv, truth = _pnp_with_outliers(100, 100, 0.5, SEED)
    out = ransac_camera_pose(jax.random.key(0), d.X, uv, K)
    assert out.fit.R.dtype == np.float64 and out.inliers.shape == (100, 100)
    precision, recall = _precision_recall(np.asarray(out.inliers), truth)
    angle = _angle_deg(out.fit.R, d.R)
    good = np.asarray(out.fit.success) & (precision > 0.95) & (recall > 0.95) & (angle < 0.5)
    assert good.mean() >= 0.99, (np.quantile(precision, 0.01), np.quantile(recall, 0.01),
                                 np.quantile(angle, 0.99))  # fmt: skip


def test_ransac_stops_early_on_clean_data_and_hits_the_cap_on_hopeless_data():
    from jax import monitoring

    d, uv, _ = _pnp_with_outliers(100, 100, 0.0, SEED + 3)
    clean = ransac_camera_pose(jax.random.key(1), d.X, uv, K, max_hypotheses=1000)
    assert (np.asarray(clean.hypotheses) == 128).all()  # one round: w = 1 needs no more
    assert np.asarray(clean.fit.success).all()
    assert (_angle_deg(clean.fit.R, d.R) < 0.5).all()

    rng = np.random.default_rng(SEED + 4)
    junk = rng.uniform([0, 0], [640, 480], size=uv.shape)
    compiles = []

    def listener(event: str, duration_secs: float, **kwargs) -> None:
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(event)

    monitoring.register_event_duration_secs_listener(listener)
    try:  # the same shapes: the cap is a traced value, nothing compiles again
        hopeless = ransac_camera_pose(jax.random.key(2), d.X, junk, K, max_hypotheses=1000)
        jax.block_until_ready(hopeless)
    finally:
        monitoring.unregister_event_duration_listener(listener)
    assert compiles == []
    assert (np.asarray(hopeless.hypotheses) == 1024).all()  # 8 rounds of 128
    assert not np.asarray(hopeless.fit.success).any()


def test_a_problem_does_not_depend_on_the_rest_of_the_batch():
    """The rounds of the problems still searching are pooled: each problem's outcome
    must still be that of its own sequential loop, whatever the other problems need
    (the shapes of the half-outlier test: the same compiled program)."""
    d, clean_uv, _ = _pnp_with_outliers(100, 100, 0.0, SEED + 8)
    rates = np.linspace(0, 0.8, 100)
    uv = clean_uv.copy()
    for b, rate in enumerate(rates):  # the first round(rate n) matches made outliers
        m = int(round(rate * 100))
        uv[b, :m] = np.random.default_rng(b).uniform([0, 0], [640, 480], size=(m, 2))
    mixed = ransac_camera_pose(jax.random.key(5), d.X, uv, K)
    drawn = np.asarray(mixed.hypotheses)
    assert drawn.min() == 128 and drawn.max() >= 512  # the loads differ
    for b in (0, 60, 99):
        alone = clean_uv.copy()
        alone[b] = uv[b]  # every other problem stops after one round
        out = ransac_camera_pose(jax.random.key(5), d.X, alone, K)
        assert int(out.hypotheses[b]) == drawn[b]
        np.testing.assert_array_equal(np.asarray(out.inliers[b]), np.asarray(mixed.inliers[b]))
        np.testing.assert_array_equal(np.asarray(out.fit.R[b]), np.asarray(mixed.fit.R[b]))


def test_ransac_camera_pose_no_wrong_success_on_few_points():
    # float32 (the other tests of the camera run in float64: one compilation each).
    d, uv, _ = _pnp_with_outliers(200, 6, 0.0, SEED + 5)
    f32 = np.float32
    out = ransac_camera_pose(jax.random.key(3), d.X.astype(f32), uv.astype(f32), K.astype(f32))
    assert out.fit.R.dtype == f32 and out.fit.t.dtype == f32
    success = np.asarray(out.fit.success)
    wrong = success & (_angle_deg(out.fit.R, d.R) > 5.0)
    assert wrong.sum() == 0
    assert success.mean() > 0.9


def test_ransac_status_carries_the_closed_form_certificate():
    """Only the last refit of the local optimisation is certified, and it must be: on
    planar targets of 6 points with the noise and a tolerance of 30 degrees stated,
    some fits are ``poorly_determined`` by a rival pose (the target's second pose)
    although their own spread is within the tolerance. The rivals are the closed
    form's other minima on the final inliers, which an uncertified refit lacks."""
    rng = np.random.default_rng(SEED + 9)
    d = synthetic_planar_pnp_problems(rng, 300, 6)
    tolerance = float(np.radians(30.0))
    options = FitOptions(noise=1.0, max_rotation_error=tolerance)
    out = ransac_camera_pose(jax.random.key(6), d.X, d.uv, K, options=options)
    flagged = np.asarray(out.fit.result == RESULTS.poorly_determined)
    narrow = UNCERTAINTY_FACTOR * np.asarray(out.fit.rotation_error) <= tolerance
    by_rival = flagged & narrow
    assert by_rival.sum() >= 5, by_rival.sum()
    success = np.asarray(out.fit.success)
    assert not (success & (_angle_deg(out.fit.R, d.R) > 30.0)).any()
    assert success.mean() > 0.5


def test_ransac_rigid_with_half_outliers():
    # float32 only: each dtype is one more compilation of the solver (tens of seconds).
    dtype = np.dtype(np.float32)
    d = synthetic_rigid_problems(np.random.default_rng(SEED + 6), 100, 100, noise=0.01,
                                 outlier_fraction=0.5)  # fmt: skip
    out = ransac_rigid(jax.random.key(4), d.P.astype(dtype), d.Q.astype(dtype), threshold=0.05)
    assert out.fit.R.dtype == dtype
    precision, recall = _precision_recall(np.asarray(out.inliers), d.inlier)
    angle = _angle_deg(out.fit.R, d.R)
    good = np.asarray(out.fit.success) & (precision > 0.95) & (recall > 0.95) & (angle < 0.5)
    assert good.mean() >= 0.99
    assert (np.asarray(out.hypotheses) == 128).all()


def test_ransac_shapes_and_errors():
    d, uv, _ = _pnp_with_outliers(2, 3, 0.0, SEED + 7)
    with pytest.raises(ValueError, match=r"ransac_camera_pose.*uv.*\(\.\.\., n, 2\)"):
        ransac_camera_pose(jax.random.key(0), d.X, d.X, K)
    with pytest.raises(ValueError, match=r"ransac_camera_pose.*at least 3"):
        ransac_camera_pose(jax.random.key(0), d.X[:, :2], uv[:, :2], K)
    with pytest.raises(ValueError, match=r"ransac_rigid.*confidence"):
        ransac_rigid(jax.random.key(0), d.X, d.X, threshold=0.1, confidence=1.0)
