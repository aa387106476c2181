"""Every core public function: eager == jit == vmap, batch shapes, dtypes, NaN, shape errors."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import so3jax as so3

from helpers import BATCH_SHAPES, random_rotations, rng


def _rot(batch, seed):
    n = int(np.prod(batch)) if batch else 1
    return random_rotations(n, seed).reshape(*batch, 3, 3)


def _vec(batch, seed, scale=1.0):
    return scale * rng(seed).normal(size=(*batch, 3))


def _angle(batch, seed):
    return rng(seed).uniform(-3, 3, size=batch)


def _mat(batch, seed):
    return rng(seed).normal(size=(*batch, 3, 3))


# name -> (function, argument makers (batch, seed) -> array, core shapes of the arguments)
CASES = {
    "hat": (so3.hat, [_vec], [(3,)]),
    "vee": (so3.vee, [_mat], [(3, 3)]),
    "exp": (so3.exp, [_vec], [(3,)]),
    "log": (so3.log, [_rot], [(3, 3)]),
    "inverse": (so3.inverse, [_rot], [(3, 3)]),
    "compose": (so3.compose, [_rot, _rot], [(3, 3), (3, 3)]),
    "apply": (so3.apply, [_rot, _vec], [(3, 3), (3,)]),
    "between": (so3.between, [_rot, _rot], [(3, 3), (3, 3)]),
    "adjoint": (so3.adjoint, [_rot], [(3, 3)]),
    "rplus": (so3.rplus, [_rot, _vec], [(3, 3), (3,)]),
    "rminus": (so3.rminus, [_rot, _rot], [(3, 3), (3, 3)]),
    "lplus": (so3.lplus, [_rot, _vec], [(3, 3), (3,)]),
    "lminus": (so3.lminus, [_rot, _rot], [(3, 3), (3, 3)]),
    "right_jacobian": (so3.right_jacobian, [_vec], [(3,)]),
    "left_jacobian": (so3.left_jacobian, [_vec], [(3,)]),
    "right_jacobian_inverse": (so3.right_jacobian_inverse, [_vec], [(3,)]),
    "left_jacobian_inverse": (so3.left_jacobian_inverse, [_vec], [(3,)]),
    "apply_jacobian": (so3.apply_jacobian, [_rot, _vec], [(3, 3), (3,)]),
    "distance": (so3.distance, [_rot, _rot], [(3, 3), (3, 3)]),
    "slerp": (so3.slerp, [_rot, _rot, _angle], [(3, 3), (3, 3), ()]),
    "rx": (so3.rx, [_angle], [()]),
    "ry": (so3.ry, [_angle], [()]),
    "rz": (so3.rz, [_angle], [()]),
    "from_axis_angle": (so3.from_axis_angle, [_vec, _angle], [(3,), ()]),
    "to_axis_angle": (so3.to_axis_angle, [_rot], [(3, 3)]),
    "project": (so3.project, [_mat], [(3, 3)]),
    "is_rotation": (so3.is_rotation, [_rot], [(3, 3)]),
}
NAMES = sorted(CASES)


def _args(name, batch, dtype=np.float64):
    fn, makers, _ = CASES[name]
    return fn, [jnp.asarray(m(batch, 100 + i), dtype) for i, m in enumerate(makers)]


def _leaves(x):
    return [np.asarray(leaf) for leaf in jax.tree_util.tree_leaves(x)]


def _assert_same(a, b, atol=1e-13):
    for x, y in zip(_leaves(a), _leaves(b), strict=True):
        assert x.shape == y.shape
        if x.dtype == bool:
            np.testing.assert_array_equal(x, y)
        else:
            np.testing.assert_allclose(x, y, atol=atol, rtol=0)


@pytest.mark.parametrize("name", NAMES)
def test_eager_jit_vmap_agree(name):
    fn, args = _args(name, (16,))
    eager = fn(*args)
    _assert_same(eager, jax.jit(fn)(*args))
    _assert_same(eager, jax.vmap(fn)(*args))


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("batch", BATCH_SHAPES, ids=str)
def test_batch_shapes(name, batch):
    fn, args = _args(name, batch)
    out = fn(*args)
    n = int(np.prod(batch)) if batch else 1
    flat_args = [a.reshape(n, *a.shape[len(batch) :]) for a in args]
    flat = fn(*flat_args)
    for leaf, flat_leaf in zip(_leaves(out), _leaves(flat), strict=True):
        assert leaf.shape[: len(batch)] == batch
        np.testing.assert_allclose(leaf.reshape(flat_leaf.shape), flat_leaf, atol=1e-13, rtol=0)


def test_broadcasting_of_leading_axes():
    A = jnp.asarray(_rot((5, 1), 1))
    B = jnp.asarray(_rot((7,), 2))
    out = so3.compose(A, B)
    assert out.shape == (5, 7, 3, 3)
    np.testing.assert_allclose(out[3, 4], np.asarray(A[3, 0]) @ np.asarray(B[4]), atol=1e-15)
    v = jnp.asarray(_vec((7,), 3))
    assert so3.apply(A, v).shape == (5, 7, 3)
    t = jnp.linspace(0, 1, 4)
    assert so3.slerp(A[0, 0], B[0], t).shape == (4, 3, 3)
    assert so3.from_axis_angle(v[0], t).shape == (4, 3, 3)


@pytest.mark.parametrize("name", NAMES)
def test_dtype_is_preserved(name, dtype):
    fn, args = _args(name, (4,), dtype)
    for leaf in _leaves(fn(*args)):
        assert leaf.dtype in (dtype, np.dtype(bool))


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("half", [jnp.float16, jnp.bfloat16], ids=["float16", "bfloat16"])
def test_half_precision_accepted(name, half):
    fn, args64 = _args(name, (4,))
    out = fn(*[a.astype(half) for a in args64])
    ref = fn(*[a.astype(half).astype(jnp.float32) for a in args64])
    for leaf, ref_leaf in zip(_leaves(out), _leaves(ref), strict=True):
        if ref_leaf.dtype == bool:
            continue
        assert leaf.dtype == half
        # Computed in float32, then rounded once to the half dtype.
        np.testing.assert_allclose(
            np.asarray(leaf, np.float32), np.asarray(ref_leaf).astype(half), atol=0, rtol=0
        )


def test_integer_input_is_promoted_to_default_float():
    assert so3.exp(jnp.array([1, 0, 0])).dtype == jnp.float64
    assert so3.hat(np.array([1, 2, 3])).dtype == jnp.float64
    assert so3.rx(1).dtype == jnp.float64
    assert so3.apply(jnp.eye(3, dtype=jnp.float32), jnp.array([1, 2, 3])).dtype == jnp.float32
    np.testing.assert_allclose(so3.log(jnp.eye(3, dtype=jnp.int32)), np.zeros(3))


@pytest.mark.parametrize("name", NAMES)
def test_nan_in_gives_nan_out(name):
    fn, args = _args(name, (2,))
    args = [a.at[0].set(jnp.nan) for a in args]
    out = fn(*args)
    for leaf in _leaves(out):
        if leaf.dtype == bool:
            assert not leaf[0]
        else:
            # Structural zeros (the diagonal of hat) may stay 0; the rest is NaN.
            assert np.isnan(leaf[0]).sum() >= leaf[0].size // 2, (name, leaf)
            # NaN does not leak into the other batch elements.
            assert not np.any(np.isnan(leaf[1])), (name, leaf)
    # ... and under jit, where nothing may raise on values either.
    jax.jit(fn)(*args)


@pytest.mark.parametrize("name", NAMES)
def test_wrong_trailing_shape_raises_with_names(name):
    fn, makers, cores = CASES[name]
    for k, core in enumerate(cores):
        if not core:
            continue  # scalar arguments broadcast: no trailing shape to check
        _, args = _args(name, (2,))
        bad_core = core[:-1] + (core[-1] + 1,)
        args[k] = jnp.zeros((2, *bad_core))
        expected = "(..., " + ", ".join(map(str, core)) + ")"
        pattern = rf"so3jax\.{name}: expected .* {re.escape(expected)}, got shape \(2, "
        with pytest.raises(ValueError, match=pattern):
            fn(*args)
        with pytest.raises(ValueError, match=pattern):
            jax.jit(fn)(*args)


def test_random_and_identity_shapes_and_dtypes(dtype):
    key = jax.random.key(1)
    for shape in BATCH_SHAPES:
        R = so3.random(key, shape, dtype)
        assert R.shape == (*shape, 3, 3) and R.dtype == dtype
        assert so3.identity(shape, dtype).shape == (*shape, 3, 3)
    assert jax.jit(lambda k: so3.random(k, (3,)))(key).shape == (3, 3, 3)
    keys = jax.random.split(key, 4)
    assert jax.vmap(lambda k: so3.random(k, (2,), dtype))(keys).shape == (4, 2, 3, 3)
