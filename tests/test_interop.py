"""Conversions to and from scipy Rotation and jaxlie SO3: round trips and agreement.

Oracles: scipy's own ``apply`` and ``as_matrix`` (float64), jaxlie's ``apply`` and
``as_matrix``, and the closed-form rotations about the coordinate axes.
"""

from __future__ import annotations

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import so3jax as so3

from helpers import BATCH_SHAPES, random_rotations, random_unit_vectors


def _batch(shape, dtype, seed=3):
    n = int(np.prod(shape, dtype=int))
    return random_rotations(n, seed).reshape(*shape, 3, 3).astype(dtype)


def test_peers_are_imported_only_when_called():
    code = (
        "import sys, so3jax\n"
        "assert 'jaxlie' not in sys.modules, 'jaxlie imported by so3jax'\n"
        "assert 'scipy.spatial.transform' not in sys.modules, 'scipy imported by so3jax'\n"
        "so3jax.to_jaxlie(so3jax.identity())\n"
        "assert 'jaxlie' in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


@pytest.mark.parametrize("shape", BATCH_SHAPES, ids=str)
def test_scipy_round_trip(shape, dtype, tol):
    R = _batch(shape, dtype)
    rot = so3.to_scipy(R)
    assert isinstance(rot, Rotation)
    if shape:
        assert rot.shape == shape
    # scipy's matrix (float64) of the exported rotation is R itself.
    np.testing.assert_allclose(rot.as_matrix(), R, atol=10 * tol)
    back = so3.from_scipy(rot, dtype=dtype)
    assert back.dtype == dtype and back.shape == (*shape, 3, 3)
    np.testing.assert_allclose(back, R, atol=10 * tol)


def test_scipy_apply_agrees():
    R = random_rotations(1000, seed=5)
    v = random_unit_vectors(1000, seed=6)
    np.testing.assert_allclose(so3.to_scipy(R).apply(v), so3.apply(R, v), atol=1e-14)
    rot = Rotation.random(1000, random_state=7)
    np.testing.assert_allclose(so3.apply(so3.from_scipy(rot), v), rot.apply(v), atol=1e-14)


def test_scipy_closed_forms():
    # Rotation by 90 degrees about z: scipy's quaternion is (x, y, z, w) = (0, 0, s, s).
    rot = so3.to_scipy(so3.rz(np.pi / 2))
    s = np.sqrt(0.5)
    np.testing.assert_allclose(rot.as_quat(), [0, 0, s, s], atol=1e-15)
    # Near pi and the identity the quaternion path keeps full accuracy.
    for w in ([np.pi - 1e-9, 0, 0], [1e-12, 0, 0], [0, 0, np.pi]):
        r = Rotation.from_rotvec(w)
        np.testing.assert_allclose(so3.from_scipy(r), r.as_matrix(), atol=1e-15)
        np.testing.assert_allclose(so3.to_scipy(r.as_matrix()).as_rotvec(), w, atol=1e-14)


def test_from_scipy_default_dtype():
    assert so3.from_scipy(Rotation.identity()).dtype == jnp.float64  # x64 on in the tests
    assert so3.from_scipy(Rotation.identity(), dtype=jnp.float32).dtype == jnp.float32


@pytest.mark.parametrize("shape", BATCH_SHAPES, ids=str)
def test_jaxlie_round_trip(shape, dtype, tol, standard_promotion):
    jaxlie = pytest.importorskip("jaxlie")
    R = jnp.asarray(_batch(shape, dtype))
    T = so3.to_jaxlie(R)
    assert isinstance(T, jaxlie.SO3)
    assert T.wxyz.shape == (*shape, 4) and T.wxyz.dtype == dtype
    np.testing.assert_allclose(T.as_matrix(), R, atol=10 * tol)
    back = so3.from_jaxlie(T)
    assert back.dtype == dtype and back.shape == (*shape, 3, 3)
    np.testing.assert_allclose(back, R, atol=10 * tol)


def test_jaxlie_apply_agrees(standard_promotion):
    jaxlie = pytest.importorskip("jaxlie")
    R = jnp.asarray(random_rotations(1000, seed=8))
    v = jnp.asarray(random_unit_vectors(1000, seed=9))
    T = jaxlie.SO3.exp(jnp.asarray(random_unit_vectors(1000, seed=10)) * 2.0)
    with jax.numpy_rank_promotion("allow"):  # jaxlie's apply relies on rank promotion
        by_jaxlie = so3.to_jaxlie(R).apply(v)
        expected = T.apply(v)
    np.testing.assert_allclose(by_jaxlie, so3.apply(R, v), atol=1e-14)
    np.testing.assert_allclose(so3.apply(so3.from_jaxlie(T), v), expected, atol=1e-14)
    # Same quaternion convention: scalar first in both libraries.
    T_z = so3.to_jaxlie(so3.rz(np.pi / 2))
    np.testing.assert_allclose(T_z.wxyz, [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-15)


def test_jaxlie_under_jit_vmap_grad(standard_promotion):
    pytest.importorskip("jaxlie")
    R = jnp.asarray(random_rotations(6, seed=11))
    eager = so3.from_jaxlie(so3.to_jaxlie(R))

    def round_trip(x):
        return so3.from_jaxlie(so3.to_jaxlie(x))

    np.testing.assert_allclose(jax.jit(round_trip)(R), eager, atol=1e-14)
    np.testing.assert_allclose(jax.vmap(round_trip)(R), eager, atol=1e-14)
    # The round trip is the identity on rotations; its derivative at the identity,
    # along a tangent direction hat(d), is hat(d) (the projection keeps so(3)).
    d = jnp.array([0.3, -0.2, 0.5])
    _, tangent = jax.jvp(round_trip, (so3.identity(),), (so3.hat(d),))
    np.testing.assert_allclose(tangent, so3.hat(d), atol=1e-12)


def test_shape_errors():
    with pytest.raises(ValueError, match=r"so3jax\.to_scipy.*\(\.\.\., 3, 3\).*\(3, 4\)"):
        so3.to_scipy(np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"so3jax\.to_jaxlie.*\(\.\.\., 3, 3\).*\(3,\)"):
        so3.to_jaxlie(np.zeros(3))

    class Fake:
        wxyz = jnp.zeros(3)

    with pytest.raises(ValueError, match=r"so3jax\.from_jaxlie.*\(\.\.\., 4\).*\(3,\)"):
        so3.from_jaxlie(Fake())


def test_nan_passes_through_jaxlie(standard_promotion):
    pytest.importorskip("jaxlie")
    R = jnp.full((3, 3), jnp.nan)
    assert bool(jnp.all(jnp.isnan(so3.from_jaxlie(so3.to_jaxlie(R)))))
