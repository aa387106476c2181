"""Core SO(3) functions against scipy (float64), closed forms and finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation, Slerp

import so3jax as so3

from helpers import (
    as_jnp,
    as_np64,
    assert_finite,
    conjugated_pi_rotations,
    edge_angles,
    edge_rotvecs,
    pi_rotations,
    random_rotations,
    random_unit_vectors,
    rng,
    rotation_angle_error,
)

N = 1000


def _random_rotvecs(n=N, max_angle=np.pi, seed=1):
    axes = random_unit_vectors(n, seed)
    angles = rng(seed).uniform(0, max_angle, size=n)
    return axes * angles[:, None]


def _sign_blind(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1))


# --------------------------------------------------------------------------- hat / vee


def test_hat_is_cross_product(dtype, tol):
    w, v = rng(2).normal(size=(2, N, 3))
    got = jnp.einsum("nij,nj->ni", so3.hat(as_jnp(w, dtype)), as_jnp(v, dtype))
    np.testing.assert_allclose(got, np.cross(w, v), atol=20 * tol, rtol=0)
    W = np.asarray(so3.hat(as_jnp(w, dtype)))
    np.testing.assert_array_equal(W, -np.swapaxes(W, -1, -2))


def test_vee_inverts_hat_and_projects(dtype):
    w = as_jnp(rng(3).normal(size=(N, 3)), dtype)
    np.testing.assert_array_equal(so3.vee(so3.hat(w)), w)
    M = rng(4).normal(size=(N, 3, 3))
    skew = 0.5 * (M - np.swapaxes(M, -1, -2))
    np.testing.assert_allclose(
        so3.vee(as_jnp(M, dtype)), so3.vee(as_jnp(skew, dtype)), atol=1e-6, rtol=0
    )


# --------------------------------------------------------------------------- exp / log


def test_exp_matches_scipy(dtype, tol):
    w = np.concatenate([_random_rotvecs(max_angle=3 * np.pi), edge_rotvecs(dtype)])
    w_d = as_jnp(w, dtype)
    ref = Rotation.from_rotvec(as_np64(w_d)).as_matrix()
    got = so3.exp(w_d)
    assert got.dtype == dtype
    err = np.abs(np.asarray(got, np.float64) - ref).max()
    assert err <= 4 * tol, err


def test_log_matches_scipy_on_random_rotations(dtype, tol):
    R = random_rotations(N, seed=5)
    R_d = as_jnp(R, dtype)
    # The reference is scipy's log of the same (rounded) matrix, in float64.
    ref = Rotation.from_matrix(as_np64(R_d)).as_rotvec()
    got = np.asarray(so3.log(R_d), np.float64)
    assert np.abs(got - ref).max() <= 4 * tol


def test_log_on_edge_corpus(dtype, tol):
    """log(exp(w)) = w for |w| <= pi, with exp done in float64 by scipy then rounded."""
    w = edge_rotvecs(dtype)
    R = as_jnp(Rotation.from_rotvec(w).as_matrix(), dtype)
    got = np.asarray(so3.log(R), np.float64)
    theta = np.linalg.norm(w, axis=-1)
    near_pi = theta > np.pi - 1e-6
    # Rounding R to the dtype moves the angle by about eps; beyond that, exact.
    err = np.abs(got - w).max(-1)
    assert err[~near_pi].max() <= 4 * tol, err[~near_pi].max()
    # Within 1e-6 of pi the rounded rotation may have crossed pi: compare rotations.
    ang = rotation_angle_error(so3.exp(as_jnp(got, dtype)), R)
    assert ang.max() <= 4 * tol, ang.max()
    assert np.all(np.linalg.norm(got, axis=-1) <= np.pi + 4 * tol)


@pytest.mark.parametrize("maker", [pi_rotations, conjugated_pi_rotations])
def test_log_at_exactly_pi(maker, dtype, tol):
    R = maker(200, seed=6)
    got = np.asarray(so3.log(as_jnp(R, dtype)), np.float64)
    ref = Rotation.from_matrix(R).as_rotvec()
    assert _sign_blind(got, ref).max() <= 8 * tol
    np.testing.assert_allclose(np.linalg.norm(got, axis=-1), np.pi, atol=8 * tol)


def test_log_near_pi_float32_beats_1e_minus_6():
    """theta in pi - 1e-5 .. pi: the float32 log is within 1e-6 rad of the truth."""
    axes = random_unit_vectors(200, seed=7)
    theta = np.pi - np.geomspace(1e-7, 1e-5, 200)
    w = axes * theta[:, None]
    R32 = as_jnp(Rotation.from_rotvec(w).as_matrix(), np.float32)
    ref = Rotation.from_matrix(np.asarray(R32, np.float64)).as_rotvec()
    got = np.asarray(so3.log(R32), np.float64)
    assert _sign_blind(got, ref).max() <= 1e-6


def test_exp_log_round_trips(dtype, tol):
    R = as_jnp(random_rotations(N, seed=8), dtype)
    assert rotation_angle_error(so3.exp(so3.log(R)), R).max() <= 4 * tol
    w = as_jnp(_random_rotvecs(seed=9, max_angle=np.pi - 1e-3), dtype)
    assert np.abs(np.asarray(so3.log(so3.exp(w)), np.float64) - np.asarray(w)).max() <= 8 * tol


def test_distance_matches_scipy_and_small_angles(dtype, tol):
    R1 = random_rotations(N, seed=10)
    R2 = random_rotations(N, seed=11)
    got = so3.distance(as_jnp(R1, dtype), as_jnp(R2, dtype))
    assert got.dtype == dtype
    ref = rotation_angle_error(np.asarray(as_jnp(R1, dtype)), np.asarray(as_jnp(R2, dtype)))
    assert np.abs(np.asarray(got) - ref).max() <= 4 * tol
    # Tiny and near-pi angles relative to the identity are resolved to relative precision.
    theta = edge_angles(dtype)
    w = theta[:, None] * random_unit_vectors(len(theta), seed=12)
    Rw = as_jnp(Rotation.from_rotvec(w).as_matrix(), dtype)
    d = np.asarray(so3.distance(so3.identity((), dtype), Rw), np.float64)
    small = theta < 1e-3
    np.testing.assert_allclose(d[small], theta[small], rtol=4 * tol, atol=0)
    assert np.abs(d - theta).max() <= 4 * tol


# --------------------------------------------------------------------------- group operations


def test_group_axioms(dtype, tol):
    A, B, C = (as_jnp(random_rotations(N, seed=s), dtype) for s in (13, 14, 15))
    AB = so3.compose(A, B)
    assert bool(jnp.all(so3.is_rotation(AB)))
    np.testing.assert_allclose(
        so3.compose(AB, C), so3.compose(A, so3.compose(B, C)), atol=8 * tol, rtol=0
    )
    I = so3.identity((), dtype)
    np.testing.assert_allclose(so3.compose(A, I), A, atol=0, rtol=0)
    np.testing.assert_allclose(so3.compose(I, A), A, atol=0, rtol=0)
    np.testing.assert_allclose(
        so3.compose(A, so3.inverse(A)), np.broadcast_to(np.eye(3), (N, 3, 3)), atol=8 * tol
    )
    np.testing.assert_allclose(
        so3.compose(A, B), np.asarray(A, np.float64) @ np.asarray(B, np.float64), atol=4 * tol
    )


def test_apply_between_adjoint(dtype, tol):
    R1, R2 = (as_jnp(random_rotations(N, seed=s), dtype) for s in (16, 17))
    v = as_jnp(rng(18).normal(size=(N, 3)), dtype)
    R1n, R2n, vn = (as_np64(x) for x in (R1, R2, v))
    np.testing.assert_allclose(so3.apply(R1, v), np.einsum("nij,nj->ni", R1n, vn), atol=8 * tol)
    np.testing.assert_allclose(so3.between(R1, R2), np.swapaxes(R1n, -1, -2) @ R2n, atol=8 * tol)
    w = as_jnp(_random_rotvecs(seed=19), dtype)
    lhs = so3.compose(R1, so3.exp(w))
    rhs = so3.compose(so3.exp(so3.apply(so3.adjoint(R1), w)), R1)
    np.testing.assert_allclose(lhs, rhs, atol=16 * tol)


def test_plus_minus(dtype, tol):
    R1, R2 = (as_jnp(random_rotations(N, seed=s), dtype) for s in (20, 21))
    d = as_jnp(_random_rotvecs(seed=22, max_angle=np.pi - 1e-2), dtype)
    R1n, R2n, dn = (as_np64(x) for x in (R1, R2, d))
    exp_d = Rotation.from_rotvec(dn).as_matrix()
    np.testing.assert_allclose(so3.rplus(R1, d), R1n @ exp_d, atol=8 * tol)
    np.testing.assert_allclose(so3.lplus(R1, d), exp_d @ R1n, atol=8 * tol)
    ref_rminus = Rotation.from_matrix(np.swapaxes(R2n, -1, -2) @ R1n).as_rotvec()
    ref_lminus = Rotation.from_matrix(R1n @ np.swapaxes(R2n, -1, -2)).as_rotvec()
    np.testing.assert_allclose(so3.rminus(R1, R2), ref_rminus, atol=16 * tol)
    np.testing.assert_allclose(so3.lminus(R1, R2), ref_lminus, atol=16 * tol)
    assert rotation_angle_error(so3.rplus(R2, so3.rminus(R1, R2)), R1).max() <= 16 * tol
    assert rotation_angle_error(so3.lplus(R2, so3.lminus(R1, R2)), R1).max() <= 16 * tol


def test_elementary_rotations_match_scipy(dtype, tol):
    a = rng(23).uniform(-np.pi, np.pi, size=N)
    a_d = as_jnp(a, dtype)
    for fn, axis in [(so3.rx, "x"), (so3.ry, "y"), (so3.rz, "z")]:
        ref = Rotation.from_euler(axis, as_np64(a_d)[:, None]).as_matrix()
        np.testing.assert_allclose(fn(a_d), ref, atol=4 * tol)
    # The seed lecture's counter-clockwise Rz(gamma).
    g = 0.3
    np.testing.assert_allclose(
        so3.rz(g), [[np.cos(g), -np.sin(g), 0], [np.sin(g), np.cos(g), 0], [0, 0, 1]], atol=1e-15
    )


def test_axis_angle(dtype, tol):
    axis = random_unit_vectors(N, seed=24)
    angle = rng(25).uniform(0, np.pi, size=N)
    R = so3.from_axis_angle(as_jnp(3 * axis, dtype), as_jnp(angle, dtype))  # axis normalised
    ref = Rotation.from_rotvec(axis * angle[:, None]).as_matrix()
    np.testing.assert_allclose(R, ref, atol=8 * tol)
    ax, an = so3.to_axis_angle(as_jnp(ref, dtype))
    np.testing.assert_allclose(an, angle, atol=8 * tol)
    np.testing.assert_allclose(
        ax[angle > 1e-3], axis[angle > 1e-3], atol=1e-5 if tol > 1e-9 else 1e-11
    )
    ax0, an0 = so3.to_axis_angle(so3.identity((), dtype))
    np.testing.assert_array_equal(ax0, [1.0, 0.0, 0.0])
    assert float(an0) == 0.0
    # A zero axis gives the identity.
    np.testing.assert_array_equal(so3.from_axis_angle(jnp.zeros(3, dtype), 1.0), np.eye(3))


def test_slerp_matches_scipy(dtype, tol):
    R1, R2 = random_rotations(50, seed=26), random_rotations(50, seed=27)
    t = np.linspace(-0.5, 1.5, 9)
    got = so3.slerp(as_jnp(R1, dtype)[:, None], as_jnp(R2, dtype)[:, None], as_jnp(t, dtype))
    assert got.shape == (50, 9, 3, 3)
    for k in range(50):
        rot = Rotation.from_matrix(np.stack([R1[k], R2[k]]))
        ref = Slerp([0.0, 1.0], rot)(np.clip(t, 0, 1)).as_matrix()
        inside = (t >= 0) & (t <= 1)
        np.testing.assert_allclose(got[k][inside], ref[inside], atol=16 * tol)
    # Extrapolation follows the same geodesic: slerp(R1, R2, 2) = R1 (R1^T R2)^2.
    two = so3.slerp(as_jnp(R1, dtype), as_jnp(R2, dtype), 2.0)
    rel = np.swapaxes(R1, -1, -2) @ R2
    np.testing.assert_allclose(two, R1 @ rel @ rel, atol=32 * tol)


# --------------------------------------------------------------------------- Jacobians


def _scipy_log(R):
    return Rotation.from_matrix(R).as_rotvec()


def _fd_right_jacobian(w, h=1e-6):
    """Central differences of d -> log(exp(w)^T exp(w + d)) with scipy, float64."""
    R = Rotation.from_rotvec(w).as_matrix()
    J = np.zeros((3, 3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        plus = _scipy_log(R.T @ Rotation.from_rotvec(w + e).as_matrix())
        minus = _scipy_log(R.T @ Rotation.from_rotvec(w - e).as_matrix())
        J[:, k] = (plus - minus) / (2 * h)
    return J


def test_right_jacobian_matches_finite_differences():
    ws = np.concatenate([_random_rotvecs(20, seed=28), edge_rotvecs(np.float64)[::7]])
    ws = ws[np.linalg.norm(ws, axis=-1) < np.pi - 1e-3]
    got = np.asarray(so3.right_jacobian(jnp.asarray(ws)))
    for w, J in zip(ws, got, strict=True):
        np.testing.assert_allclose(J, _fd_right_jacobian(w), atol=2e-8)


def test_jacobians_are_derivatives_of_defining_relations(dtype):
    ws = np.concatenate([_random_rotvecs(30, seed=29, max_angle=np.pi - 1e-2), edge_rotvecs(dtype)])
    ws = ws[np.linalg.norm(ws, axis=-1) < np.pi - 1e-2]
    w = as_jnp(ws, dtype)
    zero = jnp.zeros(3, dtype)
    atol = 1e-12 if dtype == np.float64 else 2e-5

    def right(w):
        return jax.jacfwd(lambda d: so3.log(so3.exp(w).T @ so3.exp(w + d)))(zero)

    def left(w):
        return jax.jacrev(lambda d: so3.log(so3.exp(w + d) @ so3.exp(w).T))(zero)

    def right_inv(w):
        return jax.jacfwd(lambda d: so3.log(so3.exp(w) @ so3.exp(d)))(zero)

    def left_inv(w):
        return jax.jacrev(lambda d: so3.log(so3.exp(d) @ so3.exp(w)))(zero)

    for fn, relation in [
        (so3.right_jacobian, right),
        (so3.left_jacobian, left),
        (so3.right_jacobian_inverse, right_inv),
        (so3.left_jacobian_inverse, left_inv),
    ]:
        np.testing.assert_allclose(fn(w), jax.jit(jax.vmap(relation))(w), atol=atol, rtol=0)


def test_jacobian_identities(dtype, tol):
    w = as_jnp(np.concatenate([_random_rotvecs(seed=30), edge_rotvecs(dtype)]), dtype)
    Jr, Jl = so3.right_jacobian(w), so3.left_jacobian(w)
    np.testing.assert_allclose(Jr, so3.left_jacobian(-w), atol=0)
    np.testing.assert_allclose(Jr, jnp.swapaxes(Jl, -1, -2), atol=4 * tol)
    eye = np.broadcast_to(np.eye(3), Jr.shape)
    np.testing.assert_allclose(Jr @ so3.right_jacobian_inverse(w), eye, atol=64 * tol)
    np.testing.assert_allclose(Jl @ so3.left_jacobian_inverse(w), eye, atol=64 * tol)


def test_apply_jacobian_is_linearised_rotation(dtype, tol):
    R = as_jnp(random_rotations(100, seed=31), dtype)
    v = as_jnp(rng(32).normal(size=(100, 3)), dtype)
    zero = jnp.zeros(3, dtype)
    got = so3.apply_jacobian(R, v)
    fwd = jax.jit(jax.vmap(lambda R, v: jax.jacfwd(lambda d: so3.apply(so3.lplus(R, d), v))(zero)))(
        R, v
    )
    rev = jax.jit(jax.vmap(lambda R, v: jax.jacrev(lambda d: so3.apply(so3.lplus(R, d), v))(zero)))(
        R, v
    )
    np.testing.assert_allclose(got, fwd, atol=8 * tol)
    np.testing.assert_allclose(got, rev, atol=8 * tol)
    Rv = np.einsum("nij,nj->ni", np.asarray(R, np.float64), np.asarray(v, np.float64))
    x, y, z = Rv.T
    ref = -np.stack(
        [np.stack([0 * x, -z, y], -1), np.stack([z, 0 * x, -x], -1), np.stack([-y, x, 0 * x], -1)],
        -2,
    )
    np.testing.assert_allclose(got, ref, atol=8 * tol)
    # The seed's d(Rv)/dw = -[v]x at R = I.
    np.testing.assert_allclose(
        so3.apply_jacobian(np.eye(3), np.array([1.0, 2.0, 3.0])),
        [[0, 3, -2], [-3, 0, 1], [2, -1, 0]],
        atol=0,
    )


# ------------------------------------------------------------- derivatives at the edges


def test_log_exp_derivatives_finite_and_identity_on_edge_corpus(dtype):
    w = as_jnp(edge_rotvecs(dtype), dtype)

    def round_trip(w):
        return so3.log(so3.exp(w))

    fwd = jax.jit(jax.vmap(jax.jacfwd(round_trip)))(w)
    rev = jax.jit(jax.vmap(jax.jacrev(round_trip)))(w)
    hess = jax.jit(jax.vmap(jax.hessian(lambda w: jnp.sum(round_trip(w)))))(w)
    assert_finite((fwd, rev, hess), "derivatives of log(exp(w))")
    theta = np.linalg.norm(np.asarray(w, np.float64), axis=-1)
    inside = theta < np.pi - 1e-7  # at pi itself log jumps from w to -w
    atol = 1e-12 if dtype == np.float64 else 1e-5
    eye = np.broadcast_to(np.eye(3), fwd.shape)
    np.testing.assert_allclose(np.asarray(fwd)[inside], eye[inside], atol=atol)
    np.testing.assert_allclose(np.asarray(rev)[inside], eye[inside], atol=atol)
    # The Hessian of a linear map is 0.
    np.testing.assert_allclose(
        np.asarray(hess)[inside], 0.0, atol=1e-11 if dtype == np.float64 else 1e-4
    )


@pytest.mark.parametrize("theta", [0.0, np.pi - 1e-6, np.pi - 1e-4])
def test_derivative_of_log_exp_along_axis_is_one(theta, dtype):
    """The derivative along the axis (where jaxlie's near-pi branch gives 0)."""
    axis = jnp.asarray(random_unit_vectors(1, seed=33)[0], dtype)

    def along(s):
        return jnp.dot(so3.log(so3.exp(s * axis)), axis)

    slope = jax.grad(along)(jnp.asarray(theta, dtype))
    assert abs(float(slope) - 1.0) <= (1e-13 if dtype == np.float64 else 1e-5)


def test_all_jacobians_finite_on_edge_corpus(dtype):
    w = as_jnp(edge_rotvecs(dtype), dtype)
    for fn in (
        so3.exp,
        so3.right_jacobian,
        so3.left_jacobian,
        so3.right_jacobian_inverse,
        so3.left_jacobian_inverse,
    ):
        assert_finite(fn(w), fn.__name__)
        assert_finite(jax.jit(jax.vmap(jax.jacfwd(fn)))(w), fn.__name__ + " jacfwd")
        assert_finite(jax.jit(jax.vmap(jax.jacrev(fn)))(w), fn.__name__ + " jacrev")
    R = so3.exp(w)
    assert_finite(jax.jit(jax.vmap(jax.jacrev(so3.log)))(R), "log jacrev")
    assert_finite(jax.jit(jax.vmap(jax.jacfwd(so3.log)))(R), "log jacfwd")
    I = so3.identity((), dtype)
    assert_finite(jax.jit(jax.vmap(jax.grad(lambda R: so3.distance(I, R))))(R), "distance grad")


def test_jacfwd_equals_jacrev_equals_finite_differences_for_exp_and_log():
    ws = np.concatenate([_random_rotvecs(10, seed=34), edge_rotvecs(np.float64)[::5]])
    ws = ws[np.linalg.norm(ws, axis=-1) < np.pi - 1e-3]
    w = jnp.asarray(ws)
    fwd = jax.jit(jax.vmap(jax.jacfwd(so3.exp)))(w)
    rev = jax.jit(jax.vmap(jax.jacrev(so3.exp)))(w)
    np.testing.assert_allclose(fwd, rev, atol=1e-14)
    h = 1e-6
    for i, wi in enumerate(ws):
        for k in range(3):
            e = np.zeros(3)
            e[k] = h
            fd = (
                Rotation.from_rotvec(wi + e).as_matrix() - Rotation.from_rotvec(wi - e).as_matrix()
            ) / (2 * h)
            np.testing.assert_allclose(fwd[i, ..., k], fd, atol=1e-8)
    R = so3.exp(w)
    lf = jax.jit(jax.vmap(jax.jacfwd(so3.log)))(R)
    lr = jax.jit(jax.vmap(jax.jacrev(so3.log)))(R)
    np.testing.assert_allclose(lf, lr, atol=1e-12)


# ------------------------------------------------------------- project, random, is_rotation


def test_project_is_polar_factor(dtype):
    R = random_rotations(200, seed=35)
    S = rng(36).normal(size=(200, 3, 3)) * 0.3
    P = S @ np.swapaxes(S, -1, -2) + np.eye(3)  # symmetric positive definite
    M = R @ P
    got = so3.project(as_jnp(M, dtype))
    atol = 1e-12 if dtype == np.float64 else 5e-6
    np.testing.assert_allclose(got, R, atol=atol)
    # scipy's polar decomposition, an independent algorithm.
    polar = np.stack([scipy.linalg.polar(m)[0] for m in np.asarray(as_jnp(M, dtype), np.float64)])
    np.testing.assert_allclose(got, polar, atol=atol)


def test_project_fixes_the_determinant():
    M = np.diag([3.0, 2.0, -1.0])
    np.testing.assert_allclose(so3.project(M), np.eye(3), atol=1e-15)
    M = np.diag([-3.0, 2.0, 1.0])  # maximise -3 R11 + 2 R22 + R33 over rotations
    np.testing.assert_allclose(so3.project(M), np.diag([-1.0, 1.0, -1.0]), atol=1e-15)
    out = so3.project(jnp.asarray(rng(37).normal(size=(500, 3, 3))))
    assert bool(jnp.all(so3.is_rotation(out)))


def test_project_gradient_finite_at_rotations_and_matches_polar():
    R = random_rotations(5, seed=38)
    G = rng(39).normal(size=(3, 3))

    def loss(M):
        return jnp.sum(so3.project(M) * G)

    for Rk in R:
        g = np.asarray(jax.grad(loss)(jnp.asarray(Rk)))
        assert np.all(np.isfinite(g))
        fd = np.zeros((3, 3))
        h = 1e-6
        for i in range(3):
            for j in range(3):
                E = np.zeros((3, 3))
                E[i, j] = h
                up = np.sum(scipy.linalg.polar(Rk + E)[0] * G)
                down = np.sum(scipy.linalg.polar(Rk - E)[0] * G)
                fd[i, j] = (up - down) / (2 * h)
        np.testing.assert_allclose(g, fd, atol=1e-8)
    jf = jax.jacfwd(so3.project)(jnp.asarray(R[0]))
    jr = jax.jacrev(so3.project)(jnp.asarray(R[0]))
    np.testing.assert_allclose(jf, jr, atol=1e-13)


def test_random_is_haar_uniform_and_reproducible(dtype):
    from scipy import stats

    key = jax.random.key(0)
    R = so3.random(key, (20000,), dtype)
    assert R.shape == (20000, 3, 3) and R.dtype == dtype
    np.testing.assert_array_equal(R, so3.random(key, (20000,), dtype))
    assert bool(jnp.all(so3.is_rotation(R)))
    # Haar: the angle has density (1 - cos t) / pi, CDF (t - sin t) / pi.
    theta = Rotation.from_matrix(np.asarray(R, np.float64)).magnitude()
    ks = stats.kstest(theta, lambda t: (t - np.sin(t)) / np.pi)
    assert ks.pvalue > 1e-3
    # Haar: E[R] = 0 and the axis is uniform (the mean of the rotated e_z is 0).
    assert np.abs(np.asarray(R, np.float64).mean(0)).max() < 0.03


def test_is_rotation_traceable():
    R = random_rotations(10, seed=40)
    bad = np.concatenate([R[:2] * 1.01, -R[2:4], np.full((1, 3, 3), np.nan)])
    assert bool(jnp.all(so3.is_rotation(R)))
    assert not bool(jnp.any(so3.is_rotation(bad)))
    out = jax.jit(so3.is_rotation)(jnp.asarray(np.concatenate([R, bad])))
    np.testing.assert_array_equal(out, [True] * 10 + [False] * 5)
    assert bool(so3.is_rotation(R[0] * 1.01, atol=0.1))


def test_identity():
    np.testing.assert_array_equal(so3.identity(), np.eye(3))
    out = so3.identity((2, 5), jnp.float32)
    assert out.shape == (2, 5, 3, 3) and out.dtype == jnp.float32
