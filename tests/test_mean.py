"""chordal_mean, geodesic_mean, geodesic_median, and slerp on matrices.

Oracles: scipy's ``Rotation.mean`` and ``Slerp`` (float64), stationarity measured
with scipy's logarithm, gtsam's Karcher mean (if installed), closed-form medians,
central finite differences along tangent directions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

import so3jax as so3

from helpers import BATCH_SHAPES, assert_finite, check_transforms, rng, rotation_angle_error

N = 16
MEANS = [so3.chordal_mean, so3.geodesic_mean, so3.geodesic_median]
# One jitted function each, shared by the tests: the loops compile once per shape and
# dtype, so most tests use clouds of N samples (smaller ones padded by zero weights).
JIT = {f.__name__: jax.jit(f) for f in MEANS}
C_TEST = rng(1).normal(size=(3, 3))
GRAD = {
    f.__name__: jax.jit(jax.grad(lambda R_, w_, f=f: jnp.sum(f(R_, w_) * C_TEST), argnums=(0, 1)))
    for f in MEANS
}


def _pad(R, w, n: int = N):
    """Pad a cloud to n samples with zero-weight identities."""
    k = n - R.shape[0]
    return (
        np.concatenate([R, np.broadcast_to(np.eye(3), (k, 3, 3))]),
        np.concatenate([w, np.zeros(k)]),
    )


def _cloud(n: int = N, spread: float = 0.3, seed: int = 2, batch: tuple[int, ...] = ()):
    """Rotations C exp(spread * normal) about random centres C, and weights."""
    g = rng(seed)
    size = int(np.prod(batch, dtype=int))
    centres = Rotation.random(size, random_state=seed)
    noise = Rotation.from_rotvec(spread * g.normal(size=(size * n, 3)))
    R = Rotation.concatenate([centres[k] * noise[k * n : (k + 1) * n] for k in range(size)])
    w = g.uniform(0.2, 2.0, size=(size, n))
    return (
        R.as_matrix().reshape(*batch, n, 3, 3),
        w.reshape(*batch, n),
        centres.as_matrix().reshape(*batch, 3, 3),
    )


def _scipy_logs(X, R):
    """log(X^T R_i) in float64 by scipy, shape (..., n, 3)."""
    X = np.asarray(X, np.float64)
    rel = np.swapaxes(X, -1, -2)[..., None, :, :] @ np.asarray(R, np.float64)
    return Rotation.from_matrix(rel.reshape(-1, 3, 3)).as_rotvec().reshape(rel.shape[:-1])


def _assert_l1_optimal(logs, w):
    """Optimality of the L1 cost at X from the samples' logs at X (float64, scipy).

    Off the samples the gradient sum_i w_i r_i / |r_i| vanishes; on sample k the
    subgradient condition |sum_(i != k) w_i r_i / |r_i|| <= w_k holds (Vardi-Zhang).
    """
    dist = np.linalg.norm(logs, axis=-1)
    k = np.argmin(dist)
    if dist[k] > 1e-12:
        assert np.abs(np.einsum("n,ni->i", w / dist, logs)).max() <= 1e-9
    else:
        others = np.arange(len(w)) != k
        pull = np.einsum("n,ni->i", w[others] / dist[others], logs[others])
        assert np.linalg.norm(pull) <= w[k]


def _tangent_fd(name, R, w, h=1e-6, seed=0):
    """Central difference of f(R_i exp(h e_i)) and the tangent dR_i = R_i [e_i]x."""
    e = rng(seed).normal(size=R.shape[:-1])
    plus = R @ Rotation.from_rotvec(h * e).as_matrix()
    minus = R @ Rotation.from_rotvec(-h * e).as_matrix()
    fd = (np.asarray(JIT[name](plus, w)) - np.asarray(JIT[name](minus, w))) / (2 * h)
    return fd, R @ np.asarray(jax.jit(so3.hat)(e))


# ---------------------------------------------------------------------------
# Values against oracles
# ---------------------------------------------------------------------------


def test_chordal_mean_matches_scipy(dtype):
    R, w, _ = _cloud()
    tol = 1e-13 if dtype == np.float64 else 1e-6
    for weights in (None, w):
        got = so3.chordal_mean(jnp.asarray(R, dtype), weights)
        assert got.dtype == dtype
        ref = Rotation.from_matrix(R).mean(weights).as_matrix()
        assert rotation_angle_error(got, ref) <= tol


def test_geodesic_mean_is_stationary(dtype):
    R, w, _ = _cloud()
    got = JIT["geodesic_mean"](jnp.asarray(R, dtype), jnp.asarray(w, dtype))
    assert got.dtype == dtype
    F = np.einsum("n,ni->i", w, _scipy_logs(got, R))
    if dtype == np.float64:
        assert np.abs(F).max() <= 1e-10
    else:
        # float32: the weighted mean log is zero to the dtype's resolution.
        assert np.abs(F).max() / w.sum() <= 2e-6
    # A stationary point is a minimum here: the cost grows along every axis.
    cost = np.sum(w * np.sum(_scipy_logs(got, R) ** 2, axis=-1))
    for k in range(3):
        moved = np.asarray(got, np.float64) @ Rotation.from_rotvec(1e-3 * np.eye(3)[k]).as_matrix()
        assert np.sum(w * np.sum(_scipy_logs(moved, R) ** 2, axis=-1)) > cost


@pytest.mark.parametrize("spread", [0.05, 0.3])
def test_geodesic_mean_matches_gtsam(spread):
    gtsam = pytest.importorskip("gtsam")
    R, _, _ = _cloud(spread=spread)
    ref = gtsam.FindKarcherMeanRot3([gtsam.Rot3(r) for r in R]).matrix()
    got = JIT["geodesic_mean"](R, np.ones(N))
    # gtsam stops its own iteration early: measured with scipy's log, its stationarity
    # residual |sum_i log(R^T R_i)| is 1e-8 (spread 0.05) and 5e-4 (spread 0.3), ours
    # 1e-16 and 3e-14. The two agree to within gtsam's residual / N.
    F_ref = np.abs(_scipy_logs(ref, R).sum(axis=0)).max()
    F_got = np.abs(_scipy_logs(got, R).sum(axis=0)).max()
    assert F_got <= 1e-10 and F_got <= F_ref
    assert rotation_angle_error(got, ref) <= 2.0 * F_ref / N + 1e-12


def test_geodesic_median_beats_the_means_with_outliers():
    """30 of 100 samples replaced by Haar-random rotations; inliers spread 0.05 rad."""
    R, _, C = _cloud(n=100, spread=0.05, seed=4, batch=(3,))
    R[:, :30] = Rotation.random(90, random_state=5).as_matrix().reshape(3, 30, 3, 3)
    errors = {
        name: np.degrees(rotation_angle_error(JIT[name](R, np.ones((3, 100))), C)) for name in JIT
    }
    # Measured: chordal 3.8-4.2 deg, geodesic 7.5-13 deg, median 0.7-1.3 deg.
    assert np.all(errors["geodesic_median"] < errors["chordal_mean"])
    assert np.all(errors["geodesic_median"] < errors["geodesic_mean"])
    assert np.all(errors["geodesic_median"] < 2.0)


def test_geodesic_median_is_stationary_off_samples():
    R, w, _ = _cloud()
    got = JIT["geodesic_median"](R, w)
    logs = _scipy_logs(got, R)
    dist = np.linalg.norm(logs, axis=-1)
    assert dist.min() > 1e-3  # not on a sample
    F = np.einsum("n,ni->i", w / dist, logs)
    assert np.abs(F).max() <= 1e-9
    cost = np.sum(w * dist)
    for k in range(3):
        moved = np.asarray(got) @ Rotation.from_rotvec(1e-3 * np.eye(3)[k]).as_matrix()
        assert np.sum(w * np.linalg.norm(_scipy_logs(moved, R), axis=-1)) > cost


def _symmetric_cloud():
    """A centre C and C exp(+-0.4 e_k): the chordal mean (the start) is the sample C."""
    C = Rotation.random(random_state=9).as_matrix()
    offsets = Rotation.from_rotvec(0.4 * np.concatenate([np.eye(3), -np.eye(3)])).as_matrix()
    return _pad(np.concatenate([C[None], C @ offsets]), np.ones(7))


def test_geodesic_median_on_samples():
    median = JIT["geodesic_median"]
    R, w, _ = _cloud()
    # A dominant sample (weight above the sum of all others) is the median exactly.
    w_heavy = w.copy()
    w_heavy[5] = 2.0 * w.sum()
    assert np.abs(np.asarray(median(R, w_heavy)) - R[5]).max() <= 1e-14
    # The start lands on the centre sample of a symmetric cloud, which is the median:
    # the iterate must stay there, without NaN.
    sym, w_sym = _symmetric_cloud()
    assert rotation_angle_error(median(sym, w_sym), sym[0]) <= 1e-14
    # Rotations about one axis at angles 1.0 (weight 1), 0 (weight 0.1), -0.5 (weight
    # sin 1 / sin 0.5): the chordal mean is exactly the sample at 0, which is not the
    # median; the weighted 1D median is the sample at -0.5.
    C = Rotation.random(random_state=10)
    angles = np.array([1.0, 0.0, -0.5])
    line = (C * Rotation.from_rotvec(angles[:, None] * np.array([0.0, 0.0, 1.0]))).as_matrix()
    line, w_line = _pad(line, np.array([1.0, 0.1, np.sin(1.0) / np.sin(0.5)]))
    assert rotation_angle_error(JIT["chordal_mean"](line, w_line), line[1]) <= 1e-14
    assert rotation_angle_error(median(line, w_line), line[2]) <= 1e-14


# ---------------------------------------------------------------------------
# Derivatives
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("fn", MEANS, ids=lambda f: f.__name__)
def test_mean_derivatives_match_finite_differences(fn):
    R, w, _ = _cloud()
    fd, dR = _tangent_fd(fn.__name__, R, w)
    _, jvp = jax.jit(lambda R_, dR_: jax.jvp(lambda x: fn(x, w), (R_,), (dR_,)))(R, dR)
    np.testing.assert_allclose(np.asarray(jvp), fd, atol=1e-8)
    # Reverse mode agrees with forward mode: <grad <C, f>, dR> = <C, jvp>.
    g_R, g_w = GRAD[fn.__name__](R, w)
    assert_finite((g_R, g_w), f"grad of {fn.__name__}")
    np.testing.assert_allclose(
        np.sum(np.asarray(g_R) * dR), np.sum(np.asarray(jvp) * C_TEST), atol=1e-10
    )


def test_geodesic_median_gradient_at_a_sample():
    R, w, _ = _cloud()
    w[5] = 2.0 * w.sum()
    g, g_w = (np.asarray(x) for x in GRAD["geodesic_median"](R, w))
    assert_finite((g, g_w), "grad of geodesic_median on a sample")
    # The median is the sample itself: only that sample moves it, along its tangent
    # directions: skew(R_5^T g_5) = skew(R_5^T C).
    assert np.abs(np.delete(g, 5, axis=0)).max() == 0.0
    assert np.abs(g_w).max() == 0.0

    def skew(M):
        return M - M.T

    np.testing.assert_allclose(skew(R[5].T @ g[5]), skew(R[5].T @ C_TEST), atol=1e-12)
    # When the start is on the sample (symmetric cloud) the gradient is finite too.
    assert_finite(GRAD["geodesic_median"](*_symmetric_cloud()), "grad, start on a sample")


# ---------------------------------------------------------------------------
# Transforms, batch shapes, dtypes, errors
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("fn", MEANS, ids=lambda f: f.__name__)
def test_mean_transforms_and_batch_shapes(fn):
    """Eager == jit == vmap on a (3, 1, 2, 1) batch of clouds and a (1,) batch; every
    element checked against the float64 oracles."""
    batch = BATCH_SHAPES[2]
    R, w, _ = _cloud(n=6, batch=batch)
    if fn is so3.chordal_mean:
        check_transforms(fn, R, w, atol=1e-12)
        # Weights shared by the whole batch broadcast against it.
        shared = np.asarray(fn(R, w[0, 0, 0, 0]))
        for k, X in enumerate(shared.reshape(-1, 3, 3)):
            ref = Rotation.from_matrix(R.reshape(-1, 6, 3, 3)[k]).mean(w[0, 0, 0, 0])
            assert rotation_angle_error(X, ref.as_matrix()) <= 1e-13
    else:
        # The same comparisons with vmap under jit: an eager vmap of the iterative
        # means dispatches (and compiles) each batched primitive on its own, which
        # costs tens of seconds on 2 cores and tests nothing more.
        eager = np.asarray(fn(R, w))
        np.testing.assert_allclose(np.asarray(jax.jit(fn)(R, w)), eager, atol=1e-12, rtol=0)
        vmapped = np.asarray(jax.jit(jax.vmap(fn))(R, w))
        np.testing.assert_allclose(vmapped, eager, atol=1e-12, rtol=0)
    out = np.asarray(fn(R, w))
    assert out.shape == (*batch, 3, 3)
    flat_R, flat_w = R.reshape(-1, 6, 3, 3), w.reshape(-1, 6)
    for k, X in enumerate(out.reshape(-1, 3, 3)):
        logs = _scipy_logs(X, flat_R[k])
        if fn is so3.chordal_mean:
            ref = Rotation.from_matrix(flat_R[k]).mean(flat_w[k]).as_matrix()
            assert rotation_angle_error(X, ref) <= 1e-13
        elif fn is so3.geodesic_mean:
            assert np.abs(np.einsum("n,ni->i", flat_w[k], logs)).max() <= 1e-10
        else:
            _assert_l1_optimal(logs, flat_w[k])
    assert jax.jit(fn)(R[:1, 0, 0, 0], w[:1, 0, 0, 0]).shape == (1, 3, 3)


def test_mean_dtypes_and_nan():
    R, w, _ = _cloud()
    R32, w32 = jnp.asarray(R, jnp.float32), jnp.asarray(w, jnp.float32)
    ref = JIT["geodesic_median"](R, w)
    got32 = JIT["geodesic_median"](R32, w32)
    assert got32.dtype == jnp.float32
    assert rotation_angle_error(got32, ref) <= 5e-6
    # Integer (or float64) weights do not promote float32 samples.
    assert so3.chordal_mean(R32, np.arange(N)).dtype == jnp.float32
    got16 = so3.chordal_mean(R32.astype(jnp.bfloat16))
    assert got16.dtype == jnp.bfloat16
    ref16 = Rotation.from_matrix(R).mean().as_matrix()
    assert rotation_angle_error(np.asarray(got16, np.float64), ref16) <= 0.05
    # NaN in gives NaN out, and the loops stop; no data (all weights zero) gives
    # the identity.
    bad = R.copy()
    bad[3] = np.nan
    for name in JIT:
        assert np.isnan(np.asarray(JIT[name](bad, w))).all()
        np.testing.assert_array_equal(np.asarray(JIT[name](R, np.zeros(N))), np.eye(3))


def test_iteration_options():
    """max_iter=0 returns the start, the chordal mean (scipy's); a loose tol stops early."""
    R, w, _ = _cloud()
    start = jax.jit(lambda R_, w_: so3.geodesic_median(R_, w_, max_iter=0))(R, w)
    ref = Rotation.from_matrix(R).mean(w).as_matrix()
    assert rotation_angle_error(start, ref) <= 1e-13
    loose = jax.jit(lambda R_, w_: so3.geodesic_mean(R_, w_, tol=1e-3))(R, w)
    F = np.einsum("n,ni->i", w, _scipy_logs(loose, R))
    assert 1e-12 < np.abs(F).max() / w.sum() <= 1e-3


def test_mean_shape_errors():
    with pytest.raises(
        ValueError, match=r"so3jax\.chordal_mean: expected R of shape \(\.\.\., 3, 3\)"
    ):
        so3.chordal_mean(np.zeros((4, 3, 4)))
    with pytest.raises(
        ValueError,
        match=r"so3jax\.geodesic_mean: expected R of shape \(\.\.\., n, 3, 3\), got shape \(3, 3\)",
    ):
        so3.geodesic_mean(np.eye(3))
    with pytest.raises(
        ValueError,
        match=r"so3jax\.geodesic_median: expected weights of shape \(\.\.\., n\) with n = 4",
    ):
        so3.geodesic_median(np.broadcast_to(np.eye(3), (4, 3, 3)), np.ones(3))


# ---------------------------------------------------------------------------
# slerp on matrices
# ---------------------------------------------------------------------------


def test_matrix_slerp_matches_scipy(dtype, tol):
    R1 = Rotation.random(5, random_state=21)
    R2 = Rotation.random(5, random_state=22)
    ts = np.array([0.0, 0.25, 0.5, 0.9, 1.0])
    got = jax.jit(so3.slerp)(
        jnp.asarray(R1.as_matrix()[:, None], dtype),
        jnp.asarray(R2.as_matrix()[:, None], dtype),
        jnp.asarray(ts, dtype),
    )
    assert got.shape == (5, 5, 3, 3) and got.dtype == dtype
    for k in range(5):
        ref = Slerp([0.0, 1.0], Rotation.concatenate([R1[k], R2[k]]))(ts).as_matrix()
        assert rotation_angle_error(got[k], ref).max() <= 10 * tol
