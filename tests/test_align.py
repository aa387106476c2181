"""align_vectors / align_vectors_rmsd (Kabsch, Wahba) and umeyama (similarity fit).

Oracles: scipy's ``Rotation.align_vectors`` (float64), exact noise-free
constructions, a float64 NumPy transcription of Umeyama 1991, finite differences.
"""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import so3jax as so3

from helpers import BATCH_SHAPES, assert_finite, check_transforms, rng, rotation_angle_error

N = 40


def _noisy_pairs(n: int = N, noise: float = 0.1, seed: int = 1):
    g = rng(seed)
    b = g.normal(size=(n, 3))
    R0 = Rotation.random(random_state=seed).as_matrix()
    a = b @ R0.T + noise * g.normal(size=(n, 3))
    w = g.uniform(0.1, 2.0, size=n)
    return a, b, w, R0


def _umeyama_reference(a, b, w, with_scale=True):
    """Umeyama 1991, Eqs. (34)-(42), transcribed in float64 NumPy."""
    w = w / w.sum()
    mu_a, mu_b = w @ a, w @ b
    ac, bc = a - mu_a, b - mu_b
    sigma = (w[:, None] * ac).T @ bc
    var_b = w @ np.sum(bc * bc, axis=1)
    U, D, Vt = np.linalg.svd(sigma)
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ S @ Vt
    s = np.trace(np.diag(D) @ S) / var_b if with_scale else 1.0
    return s, R, mu_a - s * R @ mu_b


# ---------------------------------------------------------------------------
# align_vectors against scipy
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("weighted", [False, True], ids=["unweighted", "weighted"])
def test_align_vectors_matches_scipy(dtype, weighted):
    a, b, w, _ = _noisy_pairs()
    weights = w if weighted else None
    R, rmsd = jax.jit(so3.align_vectors_rmsd)(jnp.asarray(a, dtype), jnp.asarray(b, dtype), weights)
    assert R.dtype == dtype and rmsd.dtype == dtype
    ref, rssd = Rotation.align_vectors(a, b, weights)
    total = w.sum() if weighted else N
    tol_r = 1e-13 if dtype == np.float64 else 2e-6
    assert rotation_angle_error(R, ref.as_matrix()) <= tol_r
    assert abs(float(rmsd) - rssd / np.sqrt(total)) <= (1e-13 if dtype == np.float64 else 1e-6)
    # Eager here, jitted above: the same kernel, up to XLA's fusion of the arithmetic.
    R_only = so3.align_vectors(jnp.asarray(a, dtype), jnp.asarray(b, dtype), weights)
    np.testing.assert_allclose(np.asarray(R_only), np.asarray(R), atol=tol_r, rtol=0)


def test_align_vectors_exact_recovery_and_reflection():
    a, b, _, R0 = _noisy_pairs(noise=0.0)
    R, rmsd = so3.align_vectors_rmsd(a, b)
    assert np.abs(np.asarray(R) - R0).max() <= 1e-12
    assert float(rmsd) <= 1e-12
    # A mirror image cannot be reached by a rotation: the determinant fix must give
    # scipy's best proper rotation, not the reflection.
    mirrored = a * np.array([1.0, 1.0, -1.0])
    R_m, rmsd_m = so3.align_vectors_rmsd(mirrored, b)
    ref, rssd = Rotation.align_vectors(mirrored, b)
    assert abs(np.linalg.det(np.asarray(R_m)) - 1.0) <= 1e-13
    assert rotation_angle_error(R_m, ref.as_matrix()) <= 1e-12
    assert abs(float(rmsd_m) - rssd / np.sqrt(N)) <= 1e-12
    assert float(rmsd_m) > 0.1


def test_align_vectors_weights_select_points():
    """Zero weights remove points: the fit equals the fit of the others alone."""
    a, b, w, _ = _noisy_pairs(noise=0.3)
    w = w * (np.arange(N) % 3 != 0)
    R = so3.align_vectors(a, b, w)
    keep = w > 0
    ref, _ = Rotation.align_vectors(a[keep], b[keep], w[keep])
    assert rotation_angle_error(R, ref.as_matrix()) <= 1e-13


def test_align_vectors_degenerate_inputs():
    g = rng(7)
    R0 = Rotation.random(random_state=7).as_matrix()
    # One pair: scipy returns the smallest rotation taking b onto a.
    b1 = g.normal(size=(1, 3))
    a1 = 2.0 * (b1 @ Rotation.random(random_state=8).as_matrix().T)
    ref, _ = Rotation.align_vectors(a1, b1)
    assert np.abs(np.asarray(so3.align_vectors(a1, b1)) - ref.as_matrix()).max() <= 1e-13
    # Antiparallel pair: a half turn mapping b onto a (no NaN).
    R_anti = np.asarray(so3.align_vectors(-b1, b1))
    assert np.isfinite(R_anti).all()
    np.testing.assert_allclose(R_anti @ b1[0], -b1[0], atol=1e-13)
    assert abs(np.trace(R_anti) + 1.0) <= 1e-13  # a rotation by pi
    # Collinear points: the line is mapped onto the line, the smallest such rotation.
    d = g.normal(size=3)
    b_line = g.normal(size=(6, 1)) * d
    a_line = b_line @ R0.T
    R_line = np.asarray(so3.align_vectors(a_line, b_line))
    np.testing.assert_allclose(R_line @ d, R0 @ d, atol=1e-13)
    # The smallest rotation taking d to R0 d, whichever point of the line scipy saw.
    ref_line, _ = Rotation.align_vectors((R0 @ d)[None], d[None])
    assert np.abs(R_line - ref_line.as_matrix()).max() <= 1e-13
    # No data: the identity, rmsd 0.
    R_none, rmsd_none = so3.align_vectors_rmsd(a_line, b_line, np.zeros(6))
    np.testing.assert_array_equal(np.asarray(R_none), np.eye(3))
    assert float(rmsd_none) == 0.0
    # NaN in gives NaN out.
    assert np.isnan(np.asarray(so3.align_vectors(a_line * np.nan, b_line))).all()


def test_align_vectors_gradients_finite_and_right():
    """d/da of a smooth scalar of R: finite at noise-free data with a repeated
    singular value (isotropic b, H = R0 * c I) and equal to central differences."""
    R0 = Rotation.random(random_state=3).as_matrix()
    b = np.concatenate([np.eye(3), -np.eye(3)]) * 1.5  # b^T b = 4.5 I
    a = b @ R0.T
    C = rng(3).normal(size=(3, 3))

    def f(a_):
        return jnp.sum(so3.align_vectors(a_, b) * C)

    grad = np.asarray(jax.jit(jax.grad(f))(a))
    assert_finite(grad, "grad of align_vectors")
    h = 1e-6
    steps = h * np.eye(a.size).reshape(a.size, *a.shape)
    f_batch = jax.jit(jax.vmap(f))
    fd = (np.asarray(f_batch(a + steps)) - np.asarray(f_batch(a - steps))) / (2 * h)
    np.testing.assert_allclose(grad, fd.reshape(a.shape), atol=1e-8)
    fwd = np.asarray(jax.jit(jax.jacfwd(f))(a))
    np.testing.assert_allclose(fwd, grad, atol=1e-12)
    # rmsd at a perfect fit: the gradient of sqrt at 0 is taken as 0, not NaN.
    g_rmsd = jax.jit(jax.grad(lambda a_: so3.align_vectors_rmsd(a_, b)[1]))(a)
    assert_finite(g_rmsd, "grad of rmsd at zero residual")
    # Collinear data: piecewise smooth, still finite.
    b_line = np.outer(np.arange(1.0, 7.0), [0.0, 0.6, 0.8])
    g_line = jax.jit(jax.grad(lambda a_: jnp.sum(so3.align_vectors(a_, b_line) * C)))(b_line @ R0.T)
    assert_finite(g_line, "grad of align_vectors on collinear data")


# ---------------------------------------------------------------------------
# umeyama
# ---------------------------------------------------------------------------


def test_umeyama_exact_recovery(dtype):
    _, b, w, R0 = _noisy_pairs(noise=0.0)
    s0, t0 = 2.5, np.array([1.0, -2.0, 0.5])
    a = s0 * b @ R0.T + t0
    s, R, t = so3.umeyama(jnp.asarray(a, dtype), jnp.asarray(b, dtype), w)
    assert s.dtype == R.dtype == t.dtype == dtype
    tol = 1e-12 if dtype == np.float64 else 5e-6
    assert abs(float(s) - s0) <= tol * s0
    assert rotation_angle_error(R, R0) <= tol
    np.testing.assert_allclose(np.asarray(t, np.float64), t0, atol=10 * tol)
    rigid = jnp.asarray(b @ R0.T + t0, dtype)
    s1, R1, t1 = so3.umeyama(rigid, jnp.asarray(b, dtype), w, with_scale=False)
    assert float(s1) == 1.0
    assert rotation_angle_error(R1, R0) <= tol
    np.testing.assert_allclose(np.asarray(t1, np.float64), t0, atol=10 * tol)


@pytest.mark.parametrize("with_scale", [True, False])
def test_umeyama_matches_reference_on_noisy_data(with_scale):
    a, b, w, _ = _noisy_pairs(noise=0.3, seed=5)
    a = 0.7 * a + np.array([3.0, 0.0, -1.0])
    s, R, t = so3.umeyama(a, b, w, with_scale=with_scale)
    s_ref, R_ref, t_ref = _umeyama_reference(a, b, w, with_scale)
    assert abs(float(s) - s_ref) <= 1e-13
    assert np.abs(np.asarray(R) - R_ref).max() <= 1e-13
    assert np.abs(np.asarray(t) - t_ref).max() <= 1e-13
    if not with_scale:
        # The rigid fit is Kabsch on centred points: scipy's rotation.
        ref, _ = Rotation.align_vectors(a - w @ a / w.sum(), b - w @ b / w.sum(), w)
        assert rotation_angle_error(R, ref.as_matrix()) <= 1e-13


def test_umeyama_degenerate_and_gradients():
    # One point: no spread, s = 1, R = I, t = a - b.
    s, R, t = so3.umeyama(np.array([[1.0, 2.0, 3.0]]), np.array([[0.5, 0.0, 0.0]]))
    assert float(s) == 1.0
    np.testing.assert_array_equal(np.asarray(R), np.eye(3))
    np.testing.assert_allclose(np.asarray(t), [0.5, 2.0, 3.0], atol=1e-15)
    # Gradient of the fit at noise-free data (repeated singular values) is finite.
    _, b, _, R0 = _noisy_pairs(noise=0.0)
    a = 2.0 * b @ R0.T + 1.0

    def loss(a_):
        s_, R_, t_ = so3.umeyama(a_, b)
        return s_ + jnp.sum(R_ * R0) + jnp.sum(t_)

    assert_finite(jax.jit(jax.grad(loss))(a), "grad of umeyama")


# ---------------------------------------------------------------------------
# Transforms, batch shapes, dtypes, shape errors
# ---------------------------------------------------------------------------


def test_align_transforms():
    g = rng(11)
    b = g.normal(size=(4, 10, 3))
    a = np.einsum("kij,knj->kni", Rotation.random(4, random_state=11).as_matrix(), b)
    a = a + 0.05 * g.normal(size=a.shape)
    w = g.uniform(size=(4, 10))
    check_transforms(so3.align_vectors_rmsd, a, b, w)
    # umeyama: vmap under jit (an eager vmap compiles every batched primitive alone).
    eager = so3.umeyama(a, b, w)
    for other in (jax.jit(so3.umeyama)(a, b, w), jax.jit(jax.vmap(so3.umeyama))(a, b, w)):
        for x, y in zip(eager, other, strict=True):
            np.testing.assert_allclose(np.asarray(y), np.asarray(x), atol=1e-12, rtol=0)


@pytest.mark.parametrize("batch", BATCH_SHAPES, ids=str)
def test_align_batch_shapes(batch):
    size = int(np.prod(batch, dtype=int))
    g = rng(13)
    b = g.normal(size=(size, 8, 3))
    Rs = Rotation.random(size, random_state=13).as_matrix()
    a = np.einsum("kij,knj->kni", Rs, b) + 0.05 * g.normal(size=b.shape)
    w = g.uniform(size=8)  # shared weights broadcast against the batch
    # jit: eager dispatch would compile every small op anew for each shape.
    R, rmsd = jax.jit(so3.align_vectors_rmsd)(a.reshape(*batch, 8, 3), b.reshape(*batch, 8, 3), w)
    assert R.shape == (*batch, 3, 3) and rmsd.shape == batch
    s, Ru, t = jax.jit(so3.umeyama)(a.reshape(*batch, 8, 3), b.reshape(*batch, 8, 3))
    assert s.shape == batch and Ru.shape == (*batch, 3, 3) and t.shape == (*batch, 3)
    for k in range(size):
        ref, _ = Rotation.align_vectors(a[k], b[k], w)
        assert rotation_angle_error(np.asarray(R).reshape(size, 3, 3)[k], ref.as_matrix()) <= 1e-13
    # b broadcast against a batch of a.
    R_b = jax.jit(so3.align_vectors)(a.reshape(*batch, 8, 3), b[0])
    assert R_b.shape == (*batch, 3, 3)


def test_align_dtypes():
    a, b, _, _ = _noisy_pairs()
    a32, b32 = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
    # Integer or float64 weights do not promote a float32 problem.
    assert so3.align_vectors(a32, b32, np.arange(N)).dtype == jnp.float32
    assert so3.umeyama(a32, b32, np.ones(N))[1].dtype == jnp.float32
    R16 = so3.align_vectors(a32.astype(jnp.bfloat16), b32.astype(jnp.bfloat16))
    assert R16.dtype == jnp.bfloat16
    ref, _ = Rotation.align_vectors(a, b)
    assert rotation_angle_error(np.asarray(R16, np.float64), ref.as_matrix()) <= 0.05
    # Integer points become JAX's default float.
    assert so3.align_vectors(np.ones((2, 3), int), np.ones((2, 3), int)).dtype == jnp.float64


# ---------------------------------------------------------------------------
# Random problems, sensitivity, primary pair: scipy float64 on the same data
# ---------------------------------------------------------------------------

EPS32 = float(np.finfo(np.float32).eps)
_WITH_SENSITIVITY = jax.jit(lambda a, b, w: so3.align_vectors(a, b, w, return_sensitivity=True))


def _random_problems(k: int = 200, n: int = 7, seed: int = 21):
    """Noisy problems, a third of them mirrored (det(U V^T) = -1), as float32-exact data."""
    g = rng(seed)
    b = g.normal(size=(k, n, 3))
    R0 = Rotation.random(k, rng=rng(seed)).as_matrix()
    a = np.einsum("kij,knj->kni", R0, b) + 0.3 * g.normal(size=(k, n, 3))
    a[::3] *= np.array([1.0, 1.0, -1.0])
    w = g.uniform(0.1, 2.0, size=(k, n))
    # Exactly representable in float32: both dtypes solve the same problem.
    return [x.astype(np.float32).astype(np.float64) for x in (a, b, w)]


def _conditioning(a, b, w):
    """sum w |a| |b| / min(s_i + s_j) (signed s): float32 rounding moves R by ~ eps times it."""
    H = np.einsum("kn,kni,knj->kij", w, a, b)
    U, s, Vt = np.linalg.svd(H)
    s[:, 2] *= np.sign(np.linalg.det(U @ Vt))
    scale = np.einsum("kn,kn,kn->k", w, np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1))
    return scale / np.minimum(s[:, 1] + s[:, 2], s[:, 0] + s[:, 2])


def test_random_problems_and_sensitivity_match_scipy(dtype):
    a, b, w = _random_problems()
    R, sens = _WITH_SENSITIVITY(*(jnp.asarray(x, dtype) for x in (a, b, w)))
    assert R.dtype == sens.dtype == dtype
    refs = [Rotation.align_vectors(*x, return_sensitivity=True) for x in zip(a, b, w, strict=True)]
    R_ref = np.stack([r[0].as_matrix() for r in refs])
    sens_ref = np.stack([r[-1] for r in refs])
    err = rotation_angle_error(R, R_ref)
    sens_err = np.abs(np.asarray(sens, np.float64) - sens_ref).max((1, 2))
    sens_err /= np.abs(sens_ref).max((1, 2))
    if dtype == np.float64:
        assert err.max() <= 1e-13
        assert sens_err.max() <= 1e-12
    else:
        # Backward stable: within 2 eps of the problem's conditioning (measured 1.6),
        # which is <= 1e-6 for the well-conditioned ones.
        cond = _conditioning(a, b, w)
        assert np.all(err <= 2 * EPS32 * cond)
        assert err[cond < 4].max() <= 1e-6
        assert sens_err.max() <= 1e-5
    # The docstring example of scipy: exact numbers.
    a_doc = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 1.0], [0.0, 1.0, 1.0]])
    b_doc = np.array([[1.0, 0.0, 0.0], [1.0, 1.1, 0.0], [1.0, 0.9, 0.0]])
    _, sens_doc = _WITH_SENSITIVITY(a_doc, b_doc, np.ones(3))
    expected = np.array([[0.2, 0.0, 0.0], [0.0, 1.5, 1.0], [0.0, 1.0, 1.0]])
    np.testing.assert_allclose(np.asarray(sens_doc), expected, atol=1e-13)
    # The default call's result is the same rotation.
    R_only = jax.jit(so3.align_vectors)(*(jnp.asarray(x, dtype) for x in (a, b, w)))
    assert R_only.dtype == dtype
    np.testing.assert_allclose(np.asarray(R_only), np.asarray(R), atol=0, rtol=0)


def test_primary_pair_matches_scipy(dtype):
    a, b, w = _random_problems(k=100, seed=22)
    k = a.shape[0]
    idx = rng(22).integers(0, a.shape[1], size=k)
    idx[0::4] = idx[1::4] = 0
    # Some primary pairs antiparallel (a_p = -2 b_p), some parallel to another pair.
    a[0::4, 0] = -2.0 * b[0::4, 0]
    b[1::4, 1], a[1::4, 1] = 3.0 * b[1::4, 0], -0.5 * a[1::4, 0]
    w[np.arange(k), idx] = np.inf
    R, rmsd = jax.jit(so3.align_vectors_rmsd)(*(jnp.asarray(x, dtype) for x in (a, b, w)))
    refs = [Rotation.align_vectors(*x) for x in zip(a, b, w, strict=True)]
    R_ref = np.stack([r[0].as_matrix() for r in refs])
    rssd = np.array([r[1] for r in refs])
    err = rotation_angle_error(R, R_ref)
    tol = 1e-13 if dtype == np.float64 else 2e-6
    if dtype == np.float64:
        assert err.max() <= tol
    else:
        # Conditioning of the angle about the primary axis: sum w |c| |a| over the norm
        # of the weighted (cos, sin) sums (c = R b), plus the primary alignment's own
        # rounding; float32 stays within 3 eps of that (measured 2.2).
        w_sec = np.where(np.isinf(w), 0.0, w)
        p = a[np.arange(k), idx] / np.linalg.norm(a[np.arange(k), idx], axis=-1, keepdims=True)
        c = np.einsum("kij,knj->kni", R_ref, b)
        c_off, a_off = np.cross(p[:, None], c), np.cross(p[:, None], a)
        cos = np.einsum("kn,kn->k", w_sec, np.sum(c_off * a_off, -1))
        sin = np.einsum("kn,kn->k", w_sec, np.sum(np.cross(c_off, a_off) * p[:, None], -1))
        size = np.einsum(
            "kn,kn,kn->k", w_sec, np.linalg.norm(c, axis=-1), np.linalg.norm(a, axis=-1)
        )
        cond = size / np.hypot(cos, sin)
        assert np.all(err <= 3 * EPS32 * (1 + cond))
        assert err[cond < 4].max() <= 1e-6
    finite_total = np.where(np.isinf(w), 0.0, w).sum(-1)
    np.testing.assert_allclose(np.asarray(rmsd) * np.sqrt(finite_total), rssd, atol=10 * tol)
    # The primary pair is aligned exactly: R b_p is along a_p.
    R = np.asarray(R, np.float64)
    rows = np.arange(k)
    primary = np.argmax(np.isinf(w), axis=-1)
    mapped = np.einsum("kij,kj->ki", R, b[rows, primary])
    target = a[rows, primary]
    unit = target / np.linalg.norm(target, axis=-1, keepdims=True)
    mapped /= np.linalg.norm(mapped, axis=-1, keepdims=True)
    assert np.abs(mapped - unit).max() <= (1e-14 if dtype == np.float64 else 1e-6)


def test_primary_pair_degenerate_cases():
    g = rng(23)
    b = g.normal(size=(4, 3))
    R0 = Rotation.random(rng=rng(23)).as_matrix()
    a = b @ R0.T + 0.1 * g.normal(size=(4, 3))
    inf = np.inf
    # Rows: primary; a large finite weight (approaches it, as scipy states); others all
    # along the primary axis (rotation about it free: the smallest rotation taking b_0
    # onto a_0, scipy's one-pair answer); then NaN rows (scipy raises): two infinite
    # weights, a negative weight, a NaN weight, a zero primary vector; last a plain fit.
    A = np.stack([a] * 7)
    B = np.stack([b] * 7)
    A[2, 1:], B[2, 1:] = [2.0 * a[0], -a[0], 0.5 * a[0]], [2.0 * b[0], -b[0], 3.0 * b[0]]
    A[6, 0] = 0.0
    W = np.array(
        [[inf, 1, 1, 1], [1e9, 1, 1, 1], [inf, 1, 1, 1], [inf, inf, 1, 1],
         [1, -1, 1, 1], [1, np.nan, 1, 1], [inf, 1, 1, 1]]
    )  # fmt: skip
    A, B, W = (
        np.concatenate([A, a[None]]),
        np.concatenate([B, b[None]]),
        np.concatenate([W, [[1.0] * 4]]),
    )
    R, sens = _WITH_SENSITIVITY(A, B, W)
    R, sens = np.asarray(R), np.asarray(sens)
    assert rotation_angle_error(R[0], R[1]) <= 1e-7
    ref = Rotation.align_vectors(a[:1], b[:1])[0]
    assert rotation_angle_error(R[2], ref.as_matrix()) <= 1e-13
    assert np.isnan(R[3:7]).all() and np.isfinite(R[7]).all()
    # Sensitivity: NaN with a primary pair (scipy raises); finite for the plain fit.
    assert np.isnan(sens[[0, 2, 3, 4, 5, 6]]).all() and np.isfinite(sens[[1, 7]]).all()
    rmsd = np.asarray(jax.jit(so3.align_vectors_rmsd)(A, B, W)[1])
    assert np.isnan(rmsd[3:7]).all() and np.isfinite(rmsd[[0, 1, 2, 7]]).all()
    # Collinear data (rotation about the line free): inf; one pair: NaN (scipy raises).
    _, sens_line = _WITH_SENSITIVITY(A[2, 1:], B[2, 1:], np.ones(3))
    _, sens_one = _WITH_SENSITIVITY(a[:1], b[:1], np.ones(1))
    assert np.isposinf(np.asarray(sens_line)).all() and np.isnan(np.asarray(sens_one)).all()


def test_minimal_rotation_near_antiparallel_pair():
    """One pair: R b = a / |a| exactly, about an axis orthogonal to both, down to a = -b."""
    g = rng(24)
    x = g.normal(size=(8, 3))
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    p = np.cross(x, g.normal(size=(8, 3)))
    p /= np.linalg.norm(p, axis=-1, keepdims=True)
    delta = np.array([0.0, 1e-15, 1e-12, 1e-9, 1e-6, 1e-3, 1.0, 3.0])[:, None]
    y = -x + delta * p
    R = np.asarray(jax.jit(so3.align_vectors)(y[:, None, :], x[:, None, :]))
    y_unit = y / np.linalg.norm(y, axis=-1, keepdims=True)
    assert np.abs(np.einsum("kij,kj->ki", R, x) - y_unit).max() <= 1e-15
    rotvec = Rotation.from_matrix(R).as_rotvec()
    assert np.abs(np.sum(rotvec * x, axis=-1)).max() <= 1e-15  # axis orthogonal to x
    # Angle pi - theta, theta = 2 asin(|x + y| / 2) in float64.
    h = np.linalg.norm(x + y_unit, axis=-1)
    theta = np.pi - 2 * np.arcsin(h / 2)
    np.testing.assert_allclose(np.linalg.norm(rotvec, axis=-1), theta, atol=1e-15, rtol=0)


# ---------------------------------------------------------------------------
# Regressions: ill-conditioned full-rank data taken as collinear
# ---------------------------------------------------------------------------


def test_ill_conditioned_data_not_taken_as_collinear():
    R_true = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    # A long vector and a short one, float32: was rz(90 deg), rmsd 1.
    a = np.array([[0.0, 100.0, 0.0], [0.0, 1.0, 1.0]], np.float32)
    b = np.array([[100.0, 0.0, 0.0], [1.0, 1.0, 0.0]], np.float32)
    R, rmsd = jax.jit(so3.align_vectors_rmsd)(a, b)
    assert rotation_angle_error(R, R_true) <= 1e-6 and float(rmsd) <= 1e-5
    # One large weight, float64: was 1.57 rad off from w = 5e12 on; scipy is right.
    a = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 1.0]])
    b = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    weights = np.array([[w_big, 1.0] for w_big in [4e12, 5e12, 1e14, 1e20, 1e200]])
    R = jax.jit(so3.align_vectors)(np.broadcast_to(a, (5, 2, 3)), b, weights)
    assert rotation_angle_error(R, R_true).max() <= 1e-13
    for w_big in weights:
        ref = Rotation.align_vectors(a, b, w_big)[0]
        assert rotation_angle_error(R_true, ref.as_matrix()) <= 1e-13
    # umeyama on noise-free elongated clouds (a corridor, a road scan), float32: was
    # 0.36 and 1.9 rad off. The float32 data's own rounding limits R to ~eps * 100.
    g = rng(25)
    for shape in [(100.0, 1.0, 1.0), (70.0, 1.0, 0.7)]:
        b = g.normal(size=(200, 3)) * np.array(shape)
        R0 = Rotation.random(rng=rng(25)).as_matrix()
        a = (b @ R0.T + np.array([5.0, -3.0, 2.0])).astype(np.float32)
        b = b.astype(np.float32)
        s, R, t = jax.jit(so3.umeyama)(a, b)
        assert rotation_angle_error(R, R0) <= 1e-5
        s_ref, R_ref, _ = _umeyama_reference(
            a.astype(np.float64), b.astype(np.float64), np.ones(200)
        )
        assert rotation_angle_error(R, R_ref) <= 1e-5
        assert abs(float(s) - s_ref) <= 1e-5


# ---------------------------------------------------------------------------
# NaN / Inf, shape errors
# ---------------------------------------------------------------------------


def test_nan_and_inf_propagate_without_leaking():
    a, b, w, _ = _noisy_pairs(n=6)
    bad = []
    for value in (np.nan, np.inf):
        for x in (a, b):
            x_bad = x.copy()
            x_bad[2, 1] = value
            bad.append((x_bad, b) if x is a else (a, x_bad))
    # A last bad row: NaN weights (gave rmsd 0 and scale 1); then a clean row.
    A = np.stack([p[0] for p in bad] + [a, a])
    B = np.stack([p[1] for p in bad] + [b, b])
    W = np.stack([w] * 4 + [np.where(np.arange(6) == 3, np.nan, w), w])
    R, rmsd = jax.jit(so3.align_vectors_rmsd)(A, B, W)
    s, R_u, t = jax.jit(so3.umeyama)(A, B, W)
    _, sens = _WITH_SENSITIVITY(A, B, W)
    for out in (R, rmsd, s, R_u, t, sens):
        out = np.asarray(out)
        assert np.isnan(out[:-1]).all()
        assert np.isfinite(out[-1]).all()


def test_non_finite_input_returns_promptly():
    """LAPACK's SVD can loop on Inf/NaN: run eager and jitted calls in a subprocess."""
    code = textwrap.dedent(
        """
        import jax
        jax.config.update("jax_enable_x64", True)
        import numpy as np
        import so3jax as so3
        for dtype, value in ((np.float32, np.inf), (np.float64, np.nan)):
            a = np.ones((4, 3), dtype) * np.arange(4)[:, None]
            a[1, 2] = value
            b = np.eye(4, 3, dtype=dtype) + 1
            for fn in (so3.align_vectors, jax.jit(so3.align_vectors)):
                assert np.isnan(np.asarray(fn(a, b))).all()
            assert np.isnan(np.asarray(jax.jit(so3.umeyama)(a, b)[1])).all()
        print("done")
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert out.returncode == 0 and "done" in out.stdout, out.stderr[-2000:]


PAIRS = "expected a and b of shapes (..., n, 3) with the same n, got shapes"


@pytest.mark.parametrize(
    ("fn", "a_shape", "b_shape", "w_shape", "message"),
    [
        ("align_vectors", (5, 2), (5, 3), None, "expected a of shape (..., 3), got shape (5, 2)"),
        ("align_vectors_rmsd", (5, 3), (3,), None, "expected b of shape (..., n, 3), got shape"),
        ("umeyama", (5, 3), (5, 3), (4,), "expected weights of shape (..., n) with n = 5, got"),
        ("align_vectors", (2, 3), (1, 3), None, f"{PAIRS} (2, 3) and (1, 3)"),
        ("align_vectors_rmsd", (4, 2, 3), (4, 3, 3), None, f"{PAIRS} (4, 2, 3) and (4, 3, 3)"),
        ("umeyama", (1, 3), (6, 3), None, f"{PAIRS} (1, 3) and (6, 3)"),
    ],
)  # fmt: skip
def test_align_shape_errors(fn, a_shape, b_shape, w_shape, message):
    weights = None if w_shape is None else np.ones(w_shape)
    with pytest.raises(ValueError, match=re.escape(f"so3jax.{fn}: {message}")):
        getattr(so3, fn)(np.zeros(a_shape), np.zeros(b_shape), weights)


def test_primary_pair_gradients():
    """Gradients through the primary branch match central differences, and the unused
    branch (an infinite weight in H) leaks no NaN."""
    a, b, w, _ = _noisy_pairs(n=5, seed=26)
    weights = np.where(np.arange(5) == 2, np.inf, w)
    C = rng(26).normal(size=(3, 3))

    def f(a_):
        return jnp.sum(so3.align_vectors(a_, b, weights) * C)

    grad = np.asarray(jax.jit(jax.grad(f))(a))
    assert_finite(grad, "grad with a primary pair")
    h = 1e-6
    steps = h * np.eye(a.size).reshape(a.size, *a.shape)
    f_batch = jax.jit(jax.vmap(f))
    fd = (np.asarray(f_batch(a + steps)) - np.asarray(f_batch(a - steps))) / (2 * h)
    np.testing.assert_allclose(grad, fd.reshape(a.shape), atol=1e-8)
