"""so3jax.fitting.solve_pnp against independent oracles.

Oracles: the true poses of noise-free synthetic scenes (general and planar), OpenCV's
SQPnP (``cv2.solvePnP``, float64) and its object-space error evaluated here in NumPy,
central finite differences. The problems of every size are padded to one point count
with zero-weight points (which also tests that those are ignored), so that one compiled
solve serves each dtype.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from so3jax.fitting._data import synthetic_pnp_problems
from so3jax.fitting._pnp import solve_pnp

from helpers import rotation_angle_error

K = np.array([500.0, 500.0, 320.0, 240.0])
SIZES = [4, 5, 6, 8, 20]
PAD = 20  # every problem padded to this many points
EXACT = 200  # noise-free problems per kind and size
NOISY = 1000  # noisy problems of 6 and of 8 points


def _planar(rng: np.random.Generator, batch: int, n: int):
    """Points on a plane in general position: the plane is seen from up to 60 degrees
    off its normal at depth 4 to 6, then placed anywhere in the world."""
    tilt = Rotation.from_rotvec(
        np.radians(60) * rng.uniform(size=(batch, 1)) * _unit(rng.normal(size=(batch, 3)))
    ).as_matrix()
    spin = np.c_[np.zeros((batch, 2)), rng.uniform(-np.pi, np.pi, batch)]
    R_plane = tilt @ Rotation.from_rotvec(spin).as_matrix()
    t_plane = np.c_[rng.uniform(-0.3, 0.3, (batch, 2)), rng.uniform(4, 6, batch)]
    S = np.c_[rng.uniform(-1, 1, (batch * n, 2)), np.zeros(batch * n)].reshape(batch, n, 3)
    P_cam = np.einsum("bij,bnj->bni", R_plane, S) + t_plane[:, None]
    G = Rotation.random(batch, rng=rng).as_matrix()  # plane -> world
    g = rng.normal(size=(batch, 3))
    X = np.einsum("bij,bnj->bni", G, S) + g[:, None]
    R = R_plane @ np.swapaxes(G, -1, -2)
    t = t_plane - np.einsum("bij,bj->bi", R, g)
    return X, P_cam[..., :2] / P_cam[..., 2:], R, t


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _pad(rng, X, xy):
    """Pad to PAD points with zero-weight junk (large, infinite and NaN coordinates)."""
    b, n, _ = X.shape
    junk_X = rng.normal(size=(b, PAD - n, 3)) * 1e3
    junk_xy = rng.normal(size=(b, PAD - n, 2))
    if PAD - n >= 2:
        junk_X[:, 0, 0], junk_xy[:, 1, 1] = np.nan, np.inf
    w = np.zeros((b, PAD))
    w[:, :n] = rng.uniform(0.5, 2.0, size=(b, n))
    return np.concatenate([X, junk_X], 1), np.concatenate([xy, junk_xy], 1), w


def _object_error(X, xy, w, R, t):
    """SQPnP's objective sum_i w_i |P_i (R X_i + t)|^2 in float64 NumPy."""
    used = w > 0
    X, xy = np.where(used[..., None], X, 0), np.where(used[..., None], xy, 0)
    u = _unit(np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], -1))
    P = np.einsum("...ij,...nj->...ni", R, X) + t[..., None, :]
    r = P - np.sum(P * u, -1, keepdims=True) * u
    return np.sum(w * np.sum(r * r, -1), -1)


def _data():
    """(X, xy, w, R, t, labels): every problem of the suite in one padded batch."""
    rng = np.random.default_rng(20261216)
    parts, labels = [], []
    for n in SIZES:
        d = synthetic_pnp_problems(rng, EXACT, n, 0.0, tuple(K))
        xy = (d.uv - K[2:]) / K[:2]
        parts.append((*_pad(rng, d.X, xy), d.R, d.t))
        labels += [("general", n, 0.0)] * EXACT
        X, xy, R, t = _planar(rng, EXACT, n)
        parts.append((*_pad(rng, X, xy), R, t))
        labels += [("planar", n, 0.0)] * EXACT
    for n in [6, 8]:
        d = synthetic_pnp_problems(rng, NOISY, n, 1.0, tuple(K))
        X, xy, w = _pad(rng, d.X, (d.uv - K[2:]) / K[:2])
        w[:, :n] = 1.0  # as OpenCV weighs them
        parts.append((X, xy, w, d.R, d.t))
        labels += [("noisy", n, 1.0)] * NOISY
    X, xy, w, R, t = (np.concatenate(a) for a in zip(*parts, strict=True))
    return X, xy, w, R, t, labels


@pytest.fixture(scope="module")
def suite():
    X, xy, w, R_true, t_true, labels = _data()
    R, t = solve_pnp(X, xy, w)
    kind = np.array([k for k, _, _ in labels])
    n = np.array([m for _, m, _ in labels])
    return dict(X=X, xy=xy, w=w, R_true=R_true, t_true=t_true, kind=kind, n=n,
                R=np.asarray(R), t=np.asarray(t))  # fmt: skip


def _opencv(cv2, X, xy, w, flag):
    """OpenCV on the points of positive weight, in pixels."""
    K3 = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])
    Rs, ts = [], []
    for b in range(len(X)):
        m = w[b] > 0
        uv = xy[b, m] * K[:2] + K[2:]
        _, rvec, tvec = cv2.solvePnP(X[b, m], uv, K3, None, flags=flag)
        Rs.append(cv2.Rodrigues(rvec)[0])
        ts.append(tvec[:, 0])
    return np.array(Rs), np.array(ts)


def test_noise_free_pose_is_the_truth(suite):
    exact = suite["kind"] != "noisy"
    err = rotation_angle_error(suite["R"][exact], suite["R_true"][exact])
    t_err = np.abs(suite["t"][exact] - suite["t_true"][exact]).max(-1)
    assert suite["R"].dtype == np.float64
    assert err.max() < 1e-9, err.max()
    assert t_err.max() < 1e-8, t_err.max()


def test_global_minimum_against_opencv_sqpnp(suite):
    """Never a higher object-space error than OpenCV's SQPnP (same objective), and the
    same pose where OpenCV finds the truth."""
    cv2 = pytest.importorskip("cv2")
    X, xy, w = suite["X"], suite["xy"], suite["w"]
    rows = np.flatnonzero(suite["kind"] == "noisy")  # unit weights, as OpenCV's
    R_cv, t_cv = _opencv(cv2, X[rows], xy[rows], w[rows], cv2.SOLVEPNP_SQPNP)
    ours = _object_error(X[rows], xy[rows], w[rows], suite["R"][rows], suite["t"][rows])
    theirs = _object_error(X[rows], xy[rows], w[rows], R_cv, t_cv)
    assert np.all(ours <= theirs * (1 + 1e-6) + 1e-15), np.max(ours - theirs)
    same = rotation_angle_error(suite["R"][rows], R_cv)
    assert np.median(same) < 1e-3  # OpenCV stops its SQP at a looser tolerance
    # Noise-free: the pose equals OpenCV's wherever OpenCV finds the truth.
    exact = np.flatnonzero((suite["kind"] != "noisy") & (suite["n"] >= 6))
    R_cv, _ = _opencv(cv2, X[exact], xy[exact], (w[exact] > 0) * 1.0, cv2.SOLVEPNP_SQPNP)
    cv_ok = rotation_angle_error(R_cv, suite["R_true"][exact]) < 1e-9
    assert cv_ok.mean() > 0.5
    assert rotation_angle_error(suite["R"][exact], R_cv)[cv_ok].max() < 1e-9


def test_noisy_no_wrong_basin(suite):
    """1 px noise at fx = 500: no problem more than 5 degrees off the truth where
    OpenCV's SQPnP is within 1 degree."""
    cv2 = pytest.importorskip("cv2")
    for n in [6, 8]:
        rows = np.flatnonzero((suite["kind"] == "noisy") & (suite["n"] == n))
        R_cv, _ = _opencv(cv2, suite["X"][rows], suite["xy"][rows], suite["w"][rows],
                          cv2.SOLVEPNP_SQPNP)  # fmt: skip
        ours = np.degrees(rotation_angle_error(suite["R"][rows], suite["R_true"][rows]))
        theirs = np.degrees(rotation_angle_error(R_cv, suite["R_true"][rows]))
        assert np.sum((ours > 5) & (theirs < 1)) == 0
        assert np.sum(ours > 5) <= np.sum(theirs > 5)


def test_float32(suite):
    """float32 stays float32; on the noise-free scenes (points 4 to 6 units deep, a 2 unit
    wide cloud) 99% of the rotations are within 1e-4 rad of the truth from 6 points on,
    1e-3 with 4 or 5."""
    exact = np.flatnonzero(suite["kind"] != "noisy")
    X, xy, w = (suite[k][exact].astype(np.float32) for k in ("X", "xy", "w"))
    # The last two made degenerate (no weight; one bearing for all, Q singular up to
    # rounding): finite all the same.
    w[-1], xy[-2] = 0, 0
    R, t = solve_pnp(X, xy, w)
    assert R.dtype == jnp.float32 and t.dtype == jnp.float32
    assert np.all(np.isfinite(R[-2:])) and np.all(np.isfinite(t[-2:]))
    R, t, exact = R[:-2], t[:-2], exact[:-2]
    err = rotation_angle_error(R, suite["R_true"][exact])
    for kind in ["general", "planar"]:
        for n in SIZES:
            sel = (suite["kind"][exact] == kind) & (suite["n"][exact] == n)
            # 4 and 5 points: a few of the scenes are ill-conditioned.
            bound = 1e-3 if n <= 5 else 1e-4
            assert np.quantile(err[sel], 0.99) < bound, (kind, n, err[sel].max())
    assert np.median(err) < 1e-5
    # The translation (the scene 4 to 6 units deep) to 2e-4 of the depth.
    t_err = np.abs(np.asarray(t, np.float64) - suite["t_true"][exact]).max(-1)
    assert np.quantile(t_err[suite["n"][exact] >= 6], 0.99) < 1e-3


def test_zero_weights_are_removed_points(suite):
    """Zero-weight points (junk included) count as removed; batch shapes broadcast."""
    rows = np.flatnonzero((suite["kind"] == "noisy") & (suite["n"] == 8))[:20]
    X, xy = suite["X"][rows, :8], suite["xy"][rows, :8]
    R, t = solve_pnp(X, xy)
    np.testing.assert_allclose(R, suite["R"][rows], atol=1e-10)
    np.testing.assert_allclose(t, suite["t"][rows], atol=1e-9)
    # (4, 1) world points against (1, 5) images: 20 problems, as written out in full.
    Xb, xyb = X[:4].reshape(4, 1, 8, 3), xy[:5].reshape(1, 5, 8, 2)
    R_b, t_b = solve_pnp(Xb, xyb, np.ones(8))
    full = solve_pnp(np.broadcast_to(Xb, (4, 5, 8, 3)).reshape(20, 8, 3),
                     np.broadcast_to(xyb, (4, 5, 8, 2)).reshape(20, 8, 2))  # fmt: skip
    assert R_b.shape == (4, 5, 3, 3) and t_b.shape == (4, 5, 3)
    np.testing.assert_allclose(R_b.reshape(20, 3, 3), full[0], atol=1e-12)
    np.testing.assert_allclose(t_b.reshape(20, 3), full[1], atol=1e-12)


def test_jit_vmap_and_derivative(suite):
    """jit of vmap of jvp (one compile): the values equal the eager call's, the tangents
    central differences of eager calls (the derivative of the minimiser)."""
    rows = np.flatnonzero((suite["kind"] == "noisy") & (suite["n"] == 8))[:20]
    X, xy = suite["X"][rows, :8], suite["xy"][rows, :8]
    dX = np.random.default_rng(1).normal(size=X.shape)

    @jax.jit
    @jax.vmap
    def pushforward(X, xy, dX):
        return jax.jvp(lambda X: solve_pnp(X, xy), (X,), (dX,))

    (R, t), (dR, dt) = pushforward(X, xy, dX)
    R_eager, t_eager = solve_pnp(X, xy)
    np.testing.assert_allclose(R, R_eager, atol=1e-12)
    np.testing.assert_allclose(t, t_eager, atol=1e-12)
    h = 1e-6
    plus, minus = solve_pnp(X + h * dX, xy), solve_pnp(X - h * dX, xy)
    np.testing.assert_allclose(dR, (plus[0] - minus[0]) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(dt, (plus[1] - minus[1]) / (2 * h), atol=1e-5)


def test_degenerate_input_is_finite_and_nan_propagates():
    X = np.random.default_rng(2).normal(size=(20, 8, 3)) + [0, 0, 6]
    xy = X[..., :2] / X[..., 2:]
    w = np.ones((20, 8))
    w[0] = 0  # no points
    w[1, 3:] = 0  # three points
    X[2] = np.linspace(0, 1, 8)[:, None] * [1, 2, 3] + [0, 0, 5]  # collinear
    xy[3] = 0  # one bearing for all
    X[4, 2, 1] = np.nan  # NaN in a used point
    w[5, 6] = np.nan  # NaN weight
    R, t = solve_pnp(X, xy, w)
    assert np.all(np.isfinite(R[:4])) and np.all(np.isfinite(t[:4]))
    assert np.all(np.isnan(R[4:6])) and np.all(np.isnan(t[4:6]))
    np.testing.assert_allclose(R[0], np.eye(3))  # nothing to fit: the identity
    np.testing.assert_allclose(t[0], np.zeros(3))
    assert np.all(np.isfinite(R[6:])) and np.all(np.isfinite(t[6:]))


def test_shape_errors_name_the_function():
    name = r"so3jax\.fitting\.solve_pnp"
    with pytest.raises(ValueError, match=name + r".*xy.*\(\.\.\., n, 2\).*\(6, 3\)"):
        solve_pnp(np.zeros((6, 3)), np.zeros((6, 3)))
    with pytest.raises(ValueError, match=name + r".*X and xy.*\(6, 3\).*\(5, 2\)"):
        solve_pnp(np.zeros((6, 3)), np.zeros((5, 2)))
    with pytest.raises(ValueError, match=name + r".*weights.*\(\.\.\., 6\)"):
        solve_pnp(np.zeros((6, 3)), np.zeros((6, 2)), np.ones(5))
