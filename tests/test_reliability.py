"""Awkward input to the core: non-finite values, extreme quaternion scales, non-rotations,
mismatched batch axes, complex dtypes, empty samples and second derivatives.

Each test pins a behaviour that is documented in the function's docstring; oracles are
scipy in float64, closed forms and central differences.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import so3jax as so3

from helpers import as_np64, random_rotations, rotation_angle_error

Q = np.array([0.3, 0.4, -0.5, 0.7])  # not unit: |Q| = 0.995
V = np.array([0.2, -1.0, 0.5])


# --------------------------------------------------------------------------- quaternion scale


def _scales(dtype) -> list[float]:
    big = 1e20 if dtype == np.float32 else 1e170
    return [big, 1.0 / big]


def test_scale_blind_quaternion_functions_are_exact_over_the_floating_range(dtype, tol):
    """q scaled by 1e20 / 1e-20 (float32) or 1e170 / 1e-170 (float64): squares would
    overflow or underflow; the answer is that of q / |q| (scipy, float64)."""
    rot = Rotation.from_quat(np.roll(Q, -1))
    unit = Q / np.linalg.norm(Q)
    other = np.array([0.9, -0.1, 0.2, 0.3])
    dist_ref = (rot.inv() * Rotation.from_quat(np.roll(other, -1))).magnitude()
    for s in _scales(dtype):
        q = jnp.asarray(Q * s, dtype)
        np.testing.assert_allclose(as_np64(so3.quat.to_matrix(q)), rot.as_matrix(), atol=4 * tol)
        np.testing.assert_allclose(
            as_np64(so3.quat.apply(q, jnp.asarray(V, dtype))), rot.apply(V), atol=4 * tol
        )
        np.testing.assert_allclose(as_np64(so3.quat.to_rotvec(q)), rot.as_rotvec(), atol=4 * tol)
        np.testing.assert_allclose(as_np64(so3.quat.normalize(q)), unit, atol=4 * tol)
        np.testing.assert_allclose(float(so3.quat.norm(q)) / s, np.linalg.norm(Q), rtol=4 * tol)
        inv = as_np64(so3.quat.inverse(q)) * s
        np.testing.assert_allclose(inv, unit * [1, -1, -1, -1] / np.linalg.norm(Q), rtol=4 * tol)
        log = as_np64(so3.quat.log(q))
        np.testing.assert_allclose(log[0], np.log(s * np.linalg.norm(Q)), rtol=4 * tol)
        np.testing.assert_allclose(log[1:], rot.as_rotvec() / 2, atol=4 * tol)
        d = so3.quat.distance(q, jnp.asarray(other * s, dtype))
        np.testing.assert_allclose(float(d), dist_ref, atol=4 * tol)
        half = so3.quat.slerp(q, jnp.asarray(other / s, dtype), jnp.asarray(0.5, dtype))
        ref = (
            Rotation.from_quat(np.roll(unit, -1))
            * (Rotation.from_quat(np.roll(unit, -1)).inv() * Rotation.from_quat(np.roll(other, -1)))
            ** 0.5
        )
        err = rotation_angle_error(so3.quat.to_matrix(half), ref.as_matrix())
        assert err < 8 * tol


@pytest.mark.parametrize("value", [0.0, np.inf, -np.inf, np.nan])
def test_a_quaternion_that_is_no_rotation_gives_nan(value, dtype):
    """Zero, Inf and NaN quaternions (in any component) give NaN in the scale-blind functions,
    and leave the other batch elements alone."""
    bad = np.array([value, 0.0, 0.0, 0.0] if value != 0 else [0.0] * 4)
    batch = jnp.asarray(np.stack([Q, bad, np.roll(bad, 2)]), dtype)
    good = jnp.asarray(Q, dtype)
    results = {
        "to_matrix": so3.quat.to_matrix(batch),
        "apply": so3.quat.apply(batch, jnp.asarray(V, dtype)),
        "to_rotvec": so3.quat.to_rotvec(batch),
        "normalize": so3.quat.normalize(batch),
        "distance q0": so3.quat.distance(batch, good),
        "distance q1": so3.quat.distance(good, batch),
        "slerp": so3.quat.slerp(batch, good, jnp.asarray(0.3, dtype)),
    }
    for name, out in results.items():
        out = np.asarray(out).reshape(3, -1)
        assert np.all(np.isfinite(out[0])), name
        assert np.all(np.isnan(out[1:])), name


def test_quaternion_norm_follows_hypot(dtype):
    q = jnp.asarray(
        [[0.0] * 4, [np.inf, 1, 0, 0], [np.inf, np.nan, 0, 0], [np.nan, 1, 0, 0]], dtype
    )
    n = np.asarray(so3.quat.norm(q))
    assert n[0] == 0 and n[1] == np.inf and n[2] == np.inf and np.isnan(n[3])
    g = jax.grad(lambda x: so3.quat.norm(x))(jnp.zeros(4, dtype))
    np.testing.assert_array_equal(np.asarray(g), 0.0)


def test_quaternion_exp_of_minus_infinity_is_the_ieee_limit(dtype):
    """exp(-Inf + v) = 0, as np.exp(-inf) = 0 (documented limit, not an error)."""
    out = so3.quat.exp(jnp.asarray([-np.inf, 0.3, 0.0, 0.0], dtype))
    np.testing.assert_array_equal(np.asarray(out), 0.0)


def test_scaled_quaternion_gradients_are_those_of_the_unit_one():
    """d/dq of a scale-blind function is unchanged by the largest-component rescale."""
    q = jnp.asarray(Q)
    f = lambda x: so3.quat.to_rotvec(x)  # noqa: E731
    J = np.asarray(jax.jacfwd(f)(q))
    h = 1e-6
    fd = np.stack(
        [(np.asarray(f(q + h * e)) - np.asarray(f(q - h * e))) / (2 * h) for e in np.eye(4)], -1
    )
    np.testing.assert_allclose(J, fd, atol=1e-8)


# --------------------------------------------------------------------------- non-rotations


def _extractions(M):
    return {
        "log": so3.log(M),
        "quat.from_matrix": so3.quat.from_matrix(M),
        "euler.from_matrix": so3.euler.from_matrix(M, "XYZ"),
        "to_axis_angle": jnp.concatenate(
            [so3.to_axis_angle(M)[0], so3.to_axis_angle(M)[1][..., None]], axis=-1
        ),
    }


def test_extraction_is_blind_to_a_positive_scale(dtype, tol):
    """c R gives the rotation R (scipy's from_matrix is exact there too)."""
    R = random_rotations(200, seed=3)
    rot = Rotation.from_matrix(R)
    for c in [2.0, 0.5, 1e-3, 1e3]:
        M = jnp.asarray(c * R, dtype)
        out = _extractions(M)
        np.testing.assert_allclose(as_np64(out["log"]), rot.as_rotvec(), atol=8 * tol)
        q_ref = rot.as_quat(canonical=True)[:, [3, 0, 1, 2]]
        q = as_np64(out["quat.from_matrix"])
        err = np.minimum(np.abs(q - q_ref).max(-1), np.abs(q + q_ref).max(-1))
        assert err.max() < 8 * tol
        R_euler = Rotation.from_euler("XYZ", as_np64(out["euler.from_matrix"])).as_matrix()
        assert rotation_angle_error(R_euler, R).max() < 8 * tol
        axis_angle = as_np64(out["to_axis_angle"])
        np.testing.assert_allclose(
            axis_angle[:, :3] * axis_angle[:, 3:], rot.as_rotvec(), atol=8 * tol
        )


def test_project_is_blind_to_scale_over_the_floating_range(dtype, tol):
    """project(c M) = project(M) for c from 1e-30 to 1e30 (float32) and 1e-300 to 1e300
    (float64), value and derivative: scipy's SVD polar factor in float64 is the oracle.
    The closed form's quartic terms underflow without rescaling (the chordal relaxation
    of a large view graph produces such tiny matrices far from its anchor)."""
    M = random_rotations(50, seed=8) + 0.3 * np.random.default_rng(9).normal(size=(50, 3, 3))
    U, _, Vt = np.linalg.svd(M)
    U[:, :, -1] *= np.sign(np.linalg.det(U @ Vt))[:, None]
    polar = U @ Vt
    tangent = np.random.default_rng(10).normal(size=M.shape)
    _, dR_unit = jax.jvp(so3.project, (jnp.asarray(M),), (jnp.asarray(tangent),))
    exponent = 30 if dtype == np.float32 else 300
    for c in [10.0**-exponent, 10.0 ** (-exponent // 2), 10.0 ** (exponent // 2), 10.0**exponent]:
        R, dR = jax.jvp(so3.project, (jnp.asarray(c * M, dtype),), (jnp.asarray(tangent, dtype),))
        assert rotation_angle_error(as_np64(R), polar).max() < 8 * tol, c
        # d project(c M)[dM] = d project(M)[dM / c].
        np.testing.assert_allclose(as_np64(dR) * c, np.asarray(dR_unit), atol=50 * tol, rtol=0)


def test_extraction_of_a_nearly_orthogonal_matrix_is_near_the_nearest_rotation():
    """M = R + delta E: the extracted rotation is within O(delta) of project(M)."""
    R = random_rotations(500, seed=4)
    E = np.random.default_rng(5).normal(size=R.shape)
    for delta in [1e-3, 1e-5]:
        M = R + delta * E
        # The nearest rotation by scipy's SVD route (float64).
        U, _, Vt = np.linalg.svd(M)
        nearest = U @ Vt
        got = np.asarray(so3.exp(so3.log(jnp.asarray(M))))
        assert rotation_angle_error(got, nearest).max() < 10 * delta


def test_extraction_of_a_reflection_or_singular_matrix_is_nan(dtype):
    R = random_rotations(4, seed=6)
    bad = np.stack([np.diag([-1.0, 1, 1]), -R[1], np.zeros((3, 3)), np.diag([1.0, 1, 0])])
    M = jnp.asarray(np.concatenate([R[:1], bad]), dtype)
    for name, out in _extractions(M).items():
        out = np.asarray(out)
        assert np.all(np.isfinite(out[0])), name
        assert np.all(np.isnan(out[1:])), name


# --------------------------------------------------------------------------- argument checks

PAIRED = [
    ("compose", lambda a, b: so3.compose(a, b), (3, 3), (3, 3)),
    ("between", lambda a, b: so3.between(a, b), (3, 3), (3, 3)),
    ("distance", lambda a, b: so3.distance(a, b), (3, 3), (3, 3)),
    ("rminus", lambda a, b: so3.rminus(a, b), (3, 3), (3, 3)),
    ("lminus", lambda a, b: so3.lminus(a, b), (3, 3), (3, 3)),
    ("apply", lambda a, b: so3.apply(a, b), (3, 3), (3,)),
    ("rplus", lambda a, b: so3.rplus(a, b), (3, 3), (3,)),
    ("lplus", lambda a, b: so3.lplus(a, b), (3, 3), (3,)),
    ("apply_jacobian", lambda a, b: so3.apply_jacobian(a, b), (3, 3), (3,)),
    ("from_axis_angle", lambda a, b: so3.from_axis_angle(a, b), (3,), ()),
    ("slerp", lambda a, b: so3.slerp(a, b, 0.5), (3, 3), (3, 3)),
    ("quat.multiply", lambda a, b: so3.quat.multiply(a, b), (4,), (4,)),
    ("quat.apply", lambda a, b: so3.quat.apply(a, b), (4,), (3,)),
    ("quat.distance", lambda a, b: so3.quat.distance(a, b), (4,), (4,)),
    ("quat.slerp", lambda a, b: so3.quat.slerp(a, b, 0.5), (4,), (4,)),
]


@pytest.mark.parametrize(("name", "fn", "core_a", "core_b"), PAIRED, ids=[p[0] for p in PAIRED])
def test_batch_axes_that_do_not_broadcast_raise_naming_the_function(name, fn, core_a, core_b):
    a = jnp.ones((2, *core_a))
    b = jnp.ones((3, *core_b))
    with pytest.raises(ValueError, match=rf"so3jax\.{name}: the batch axes .* \(2,\).*\(3,\)"):
        fn(a, b)


@pytest.mark.parametrize(
    ("name", "call"),
    [
        ("exp", lambda x: so3.exp(x[:3])),
        ("log", lambda x: so3.log(x[:9].reshape(3, 3))),
        ("quat.to_matrix", lambda x: so3.quat.to_matrix(x[:4])),
        ("euler.to_matrix", lambda x: so3.euler.to_matrix(x[:3], "xyz")),
        ("compose", lambda x: so3.compose(jnp.eye(3), x[:9].reshape(3, 3))),
    ],
)
def test_complex_input_is_rejected(name, call):
    x = jnp.ones(9, jnp.complex64) * (1 + 1j)
    with pytest.raises(ValueError, match=rf"so3jax\.{name}: expected \w+ to be real"):
        call(x)


def test_means_of_no_samples_are_the_identity():
    empty = jnp.zeros((2, 0, 3, 3))
    for mean in (so3.chordal_mean, so3.geodesic_mean, so3.geodesic_median):
        np.testing.assert_array_equal(
            np.asarray(mean(empty)), np.broadcast_to(np.eye(3), (2, 3, 3))
        )


# --------------------------------------------------------------------------- second derivatives


def _hessian_rotations() -> np.ndarray:
    axis = np.array([0.48, -0.6, 0.64])
    return np.stack(
        [
            np.eye(3),
            Rotation.from_rotvec([0.3, 0, 0]).as_matrix(),
            Rotation.from_rotvec([np.pi, 0, 0]).as_matrix(),
            Rotation.from_rotvec(np.pi * axis).as_matrix(),
            Rotation.from_euler("xyz", [0.3, np.pi / 2, -0.2]).as_matrix(),  # gimbal lock
        ]
    )


def test_hessian_of_project_is_finite_and_matches_differences_of_its_jacobian(dtype):
    Rs = _hessian_rotations()
    f = lambda M: so3.project(M)[0, 1] + 0.5 * so3.project(M)[2, 0]  # noqa: E731
    H = jax.jit(jax.vmap(jax.hessian(f)))(jnp.asarray(Rs, dtype))
    assert np.all(np.isfinite(np.asarray(H)))
    if dtype == np.float64:
        grad = jax.jit(jax.grad(f))
        h = 1e-5
        E = np.random.default_rng(7).normal(size=(3, 3))
        for k, R in enumerate(Rs):
            fd = np.asarray(grad(jnp.asarray(R + h * E))) - np.asarray(grad(jnp.asarray(R - h * E)))
            fd /= 2 * h
            np.testing.assert_allclose(np.einsum("ijkl,kl->ij", np.asarray(H[k]), E), fd, atol=1e-7)


def _hvp(f, x, v):
    """Hessian-vector product of a scalar f: forward over reverse (one compiled call)."""
    return jax.jit(lambda x, v: jax.jvp(jax.grad(f), (x,), (v,))[1])(x, v)


def test_second_derivatives_of_chordal_mean_and_align_vectors_are_finite(dtype):
    g = np.random.default_rng(8)
    R = jnp.asarray(_hessian_rotations(), dtype)
    dR = jnp.asarray(g.normal(size=R.shape), dtype)
    hvp = _hvp(lambda x: so3.chordal_mean(x)[0, 2], R, dR)
    assert np.all(np.isfinite(np.asarray(hvp)))
    a = jnp.asarray(g.normal(size=(5, 3)), dtype)
    b = jnp.asarray(np.asarray(so3.apply(R[3], a)), dtype)
    da = jnp.asarray(g.normal(size=(5, 3)), dtype)
    hvp = _hvp(lambda x: so3.align_vectors(x, b)[1, 0], a, da)
    assert np.all(np.isfinite(np.asarray(hvp)))


# --------------------------------------------------------------------------- no hang on Inf


def test_project_and_chordal_mean_return_nan_on_infinite_input_without_hanging():
    """A general SVD loops forever on non-finite input in LAPACK; these must return."""
    script = textwrap.dedent(
        """
        import jax, jax.numpy as jnp, numpy as np
        import so3jax as so3
        M = jnp.stack([jnp.eye(3), jnp.full((3, 3), jnp.inf)])
        for f in (so3.project, jax.jit(so3.project)):
            out = np.asarray(f(M))
            assert np.all(np.isfinite(out[0])) and np.all(np.isnan(out[1]))
        assert np.all(np.isnan(np.asarray(so3.chordal_mean(M))))
        print("ok")
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"
