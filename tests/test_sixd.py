"""The 6D representation (Zhou et al.): Gram-Schmidt against a NumPy QR reference."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import so3jax as so3

from helpers import (
    BATCH_SHAPES,
    as_jnp,
    assert_finite,
    broadcast_to_batch,
    check_transforms,
    random_rotations,
    rng,
)


def qr_reference(x: np.ndarray) -> np.ndarray:
    """float64 reference: Q of the QR factorisation of [a1 a2] with R_ii > 0, then b1 x b2."""
    A = np.stack([x[..., :3], x[..., 3:]], axis=-1).astype(np.float64)
    Q, Rr = np.linalg.qr(A)
    Q = Q * np.sign(np.diagonal(Rr, axis1=-2, axis2=-1))[..., None, :]
    return np.concatenate([Q, np.cross(Q[..., 0], Q[..., 1])[..., None]], axis=-1)


def assert_rotations(R: np.ndarray, atol: float) -> None:
    R = np.asarray(R, np.float64)
    err = np.swapaxes(R, -1, -2) @ R - np.eye(3)
    assert np.abs(err).max() <= atol
    assert np.abs(np.linalg.det(R) - 1.0).max() <= atol


def test_round_trip(dtype, tol):
    R = random_rotations(500, seed=1).astype(dtype)
    x = so3.to_6d(as_jnp(R, dtype))
    assert x.dtype == dtype and x.shape == (500, 6)
    back = so3.from_6d(x)
    np.testing.assert_allclose(np.asarray(back, np.float64), R, atol=tol, rtol=0)


def test_to_6d_is_first_two_columns(dtype):
    M = rng(2).normal(size=(20, 3, 3)).astype(dtype)
    x = np.asarray(so3.to_6d(as_jnp(M, dtype)))
    np.testing.assert_array_equal(x, np.concatenate([M[:, :, 0], M[:, :, 1]], axis=-1))


def test_gram_schmidt_of_random_vectors(dtype, tol):
    x = rng(3).normal(size=(1000, 6)).astype(dtype)
    tiny, huge = (1e-300, 1e300) if dtype == np.float64 else (1e-35, 1e35)
    x[:10] *= tiny  # scale does not matter, even where squares would under/overflow
    x[10:20] *= huge
    x[20:30, :3] *= tiny
    x[30:40, 3:] *= huge
    R = np.asarray(so3.from_6d(as_jnp(x, dtype)), np.float64)
    assert_rotations(R, 4 * tol)
    # Conditioning of the reference: 1 / sin of the angle between a1 and a2. The
    # reference sees unit-scale vectors (the map depends on directions only).
    a1, a2 = x[:, :3].astype(np.float64), x[:, 3:].astype(np.float64)
    a1 = a1 / np.abs(a1).max(axis=-1, keepdims=True)
    a2 = a2 / np.abs(a2).max(axis=-1, keepdims=True)
    sin = np.linalg.norm(np.cross(a1, a2), axis=-1) / (
        np.linalg.norm(a1, axis=-1) * np.linalg.norm(a2, axis=-1)
    )
    err = np.abs(R - qr_reference(np.concatenate([a1, a2], -1))).max(axis=(-2, -1)) * sin
    assert err.max() <= 4 * tol


def test_nearly_parallel_columns_stay_orthonormal(dtype, tol):
    a1 = rng(4).normal(size=(200, 3))
    a2 = 3.0 * a1 + 1e-5 * rng(5).normal(size=(200, 3))
    x = np.concatenate([a1, a2], axis=-1).astype(dtype)
    R = so3.from_6d(as_jnp(x, dtype))
    assert_rotations(R, 4 * tol)


def test_degenerate_inputs():
    cases = np.array(
        [
            [0, 0, 0, 0, 1, 0],  # a1 = 0: b1 = e_x, then a2 = e_y is kept
            [2, 0, 0, 4, 0, 0],  # parallel: b2 from the axis least aligned with b1 (e_y)
            [2, 0, 0, 0, 0, 0],  # a2 = 0
            [0, 0, 0, 0, 0, 0],  # both zero
            [0, 0, 3, 0, 0, -1],  # antiparallel along e_z: least aligned axis e_x
        ],
        dtype=np.float64,
    )
    want = np.array(
        [np.eye(3), np.eye(3), np.eye(3), np.eye(3), [[0, 1, 0], [0, 0, 1], [1, 0, 0]]],
        dtype=np.float64,
    )
    R = so3.from_6d(jnp.asarray(cases))
    np.testing.assert_allclose(np.asarray(R), want, atol=1e-15, rtol=0)
    assert_rotations(R, 1e-15)


def test_gradients_finite(dtype):
    x = rng(6).normal(size=(50, 6))
    degenerate = np.array(
        [[0, 0, 0, 0, 1, 0], [2, 0, 0, 4, 0, 0], [2, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]]
    )
    x = as_jnp(np.concatenate([x, degenerate]), dtype)
    weights = as_jnp(rng(7).normal(size=(54, 3, 3)), dtype)

    def loss(x):
        return jnp.sum(weights * so3.from_6d(x))

    assert_finite(jax.grad(loss)(x), "reverse")
    assert_finite(jax.jvp(loss, (x,), (jnp.ones_like(x),))[1], "forward")
    R = as_jnp(random_rotations(5, seed=8), dtype)
    assert_finite(jax.grad(lambda R: jnp.sum(so3.to_6d(R) ** 2))(R))


def test_jacobian_matches_finite_differences():
    x = jnp.asarray(rng(9).normal(size=(4, 6)))
    d = jnp.asarray(rng(10).normal(size=(4, 6)))
    h = 1e-6

    @jax.jit  # one compilation instead of many eager primitives
    def derivatives(x, d):
        def along(t):
            return so3.from_6d(x + t * d)

        fd = (along(h) - along(-h)) / (2 * h)
        return fd, jax.jacfwd(along)(0.0), jax.jacrev(along)(0.0)

    fd, fwd, rev = derivatives(x, d)
    np.testing.assert_allclose(fwd, fd, atol=1e-7, rtol=0)
    np.testing.assert_allclose(rev, fwd, atol=1e-12, rtol=0)


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_batch_shapes(batch, dtype, tol):
    R = broadcast_to_batch(random_rotations(1, seed=11)[0], batch, 2)
    x = so3.to_6d(as_jnp(R, dtype))
    assert x.shape == (*batch, 6) and x.dtype == dtype
    back = so3.from_6d(x)
    assert back.shape == (*batch, 3, 3) and back.dtype == dtype
    np.testing.assert_allclose(np.asarray(back, np.float64), R, atol=tol, rtol=0)


@pytest.mark.parametrize(
    "fn, shape, expected",
    [
        (so3.from_6d, (3,), r"\(\.\.\., 6\)"),
        (so3.from_6d, (2, 6, 1), r"\(\.\.\., 6\)"),
        (so3.to_6d, (3, 2), r"\(\.\.\., 3, 3\)"),
    ],
)
def test_shape_errors(fn, shape, expected):
    with pytest.raises(ValueError, match=rf"so3jax\.{fn.__name__}.*{expected}.*got shape"):
        fn(jnp.zeros(shape))


def test_dtype_policy():
    x = np.array([1.0, 0.1, 0.0, 0.0, 1.0, 0.2])
    assert so3.from_6d(jnp.asarray(x, jnp.float32)).dtype == jnp.float32
    assert so3.from_6d(jnp.array([1, 0, 0, 0, 1, 0])).dtype == jnp.float64
    for half in [jnp.float16, jnp.bfloat16]:
        R = so3.from_6d(jnp.asarray(x, half))
        assert R.dtype == half
        np.testing.assert_allclose(np.asarray(R, np.float64), qr_reference(x), atol=1e-2)
        assert so3.to_6d(R).dtype == half


def test_transforms():
    x = jnp.asarray(rng(12).normal(size=(8, 6)))
    check_transforms(so3.from_6d, x)
    check_transforms(so3.to_6d, so3.from_6d(x))


def test_nan_in_nan_out():
    nan = np.nan
    assert np.all(np.isnan(np.asarray(so3.from_6d(jnp.array([nan, 0, 0, 0, 1, 0])))))
    # A NaN in a2 spoils the columns that depend on it.
    R = np.asarray(so3.from_6d(jnp.array([1.0, 0, 0, 0, nan, 0])))
    assert np.all(np.isnan(R[:, 1:]))
