"""so3jax.quat against independent oracles: the Hamilton table, scipy float64, closed forms,
power series, finite differences."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation, Slerp

import so3jax as so3

from helpers import (
    BATCH_SHAPES,
    assert_finite,
    check_transforms,
    conjugated_pi_rotations,
    edge_rotvecs,
    pi_rotations,
    random_rotations,
    random_unit_vectors,
    rng,
)

Q = so3.quat

# ---------------------------------------------------------------------------
# Independent oracles (numpy float64, written from the seed's formulas)
# ---------------------------------------------------------------------------


def np_multiply(p, q):
    """pq = (p0 q0 - p.q, p0 q + q0 p + p x q)."""
    p, q = np.broadcast_arrays(np.array(p, np.float64), np.array(q, np.float64))
    p0, pv, q0, qv = p[..., :1], p[..., 1:], q[..., :1], q[..., 1:]
    w = p0 * q0 - np.sum(pv * qv, -1, keepdims=True)
    return np.concatenate([w, p0 * qv + q0 * pv + np.cross(pv, qv)], -1)


def np_conj(q):
    return np.concatenate([q[..., :1], -q[..., 1:]], -1)


def np_exp_series(q, terms=60):
    """sum_n q^n / n!, the definition of the quaternion exponential."""
    q = np.array(q, np.float64)
    term = np.zeros_like(q)
    term[..., 0] = 1.0
    total = term.copy()
    for n in range(1, terms):
        term = np_multiply(term, q) / n
        total = total + term
    return total


def scipy_quat(R):
    """float64 unit quaternions (w, x, y, z) of rotations, from scipy."""
    return Rotation.from_matrix(np.array(R, np.float64)).as_quat(scalar_first=True)


def sp_rot(q):
    return Rotation.from_quat(np.array(q, np.float64).reshape(-1, 4), scalar_first=True)


def sign_blind_err(a, b):
    a, b = np.array(a, np.float64), np.array(b, np.float64)
    return np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1))


def rot_angle_between(qa, qb):
    """Angle of the rotation between two quaternion batches, by scipy in float64."""
    return (sp_rot(qa).inv() * sp_rot(qb)).magnitude()


def random_quats(n, seed=0):
    """Random unit quaternions from scipy (an independent generator), float64."""
    return Rotation.random(n, random_state=seed).as_quat(scalar_first=True)


def general_quats(n, seed=1):
    """Non-unit quaternions with components ~ N(0, 1)."""
    return rng(seed).normal(size=(n, 4))


def edge_quats(dtype):
    """The edge corpus as quaternions, both signs, plus w ~ 1e-12 and w ~ -1 cases."""
    q = Rotation.from_rotvec(edge_rotvecs(dtype)).as_quat(scalar_first=True)
    extra = np.array(
        [
            [1e-12, 0.0, 1.0, 0.0],
            [1e-12, 1.0, 2.0, 3.0],
            [-1e-12, 0.0, 0.0, 1.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.6, 0.0, -0.8],
            [-1.0, 0.0, 0.0, 0.0],
            [-1.0, 1e-8, 0.0, 0.0],
            [-1.0, 1e-12, -2e-12, 3e-12],
            [1.0, 1e-12, 0.0, 0.0],
        ]
    )
    extra /= np.linalg.norm(extra, axis=-1, keepdims=True)
    q = np.concatenate([q, extra])
    return np.concatenate([q, -q])


def cast(x, dtype):
    """Round to dtype and give back both the jax array and its exact float64 value."""
    x = np.array(x).astype(dtype)
    return jnp.array(x), x.astype(np.float64)


def fd_jacobian(f, x, h=1e-6):
    """Central finite differences in float64, flat in the input."""
    x = np.array(x, np.float64)
    cols = []
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = h
        e = e.reshape(x.shape)
        cols.append((np.array(f(x + e)) - np.array(f(x - e))) / (2 * h))
    return np.stack(cols, -1).reshape(np.shape(f(x)) + x.shape)


def check_grads(f, points, atol=1e-6, h=1e-6):
    """jacfwd == jacrev == central finite differences, all finite, at each point (float64).

    One compiled call per derivative mode for the whole batch of points.
    """
    X = jnp.asarray(np.stack([np.asarray(p, np.float64) for p in points]))
    shape = X.shape[1:]
    jf = np.array(jax.jit(jax.vmap(jax.jacfwd(f)))(X))
    jr = np.array(jax.jit(jax.vmap(jax.jacrev(f)))(X))
    assert_finite(jf, "jacfwd")
    assert_finite(jr, "jacrev")
    np.testing.assert_allclose(jf, jr, atol=1e-12, rtol=0)
    m = int(np.prod(shape, dtype=int))
    E = jnp.asarray(h * np.eye(m).reshape((m, *shape)))
    fv = jax.jit(jax.vmap(jax.vmap(f)))
    fd = (np.array(fv(X[:, None] + E[None])) - np.array(fv(X[:, None] - E[None]))) / (2 * h)
    fd = np.moveaxis(fd, 1, -1).reshape(jf.shape)
    np.testing.assert_allclose(jf, fd, atol=atol, rtol=0)


# ---------------------------------------------------------------------------
# Algebra
# ---------------------------------------------------------------------------

BASIS = {name: np.eye(4)[i] for i, name in enumerate("1ijk")}


@pytest.mark.parametrize(
    "a, b, sign, c",
    [
        ("i", "j", 1, "k"),
        ("j", "i", -1, "k"),
        ("j", "k", 1, "i"),
        ("k", "j", -1, "i"),
        ("k", "i", 1, "j"),
        ("i", "k", -1, "j"),
        ("i", "i", -1, "1"),
        ("j", "j", -1, "1"),
        ("k", "k", -1, "1"),
        ("1", "i", 1, "i"),
        ("k", "1", 1, "k"),
    ],
)
def test_hamilton_table(a, b, sign, c, dtype):
    got = Q.multiply(jnp.array(BASIS[a], dtype), jnp.array(BASIS[b], dtype))
    assert got.dtype == dtype
    np.testing.assert_array_equal(np.array(got), sign * BASIS[c])


def test_ijk_is_minus_one(dtype):
    i, j, k = (jnp.array(BASIS[n], dtype) for n in "ijk")
    np.testing.assert_array_equal(np.array(Q.multiply(Q.multiply(i, j), k)), -BASIS["1"])


def test_multiply_against_formula(dtype, tol):
    p, p64 = cast(general_quats(1000, 1), dtype)
    q, q64 = cast(general_quats(1000, 2), dtype)
    ref = np_multiply(p64, q64)
    scale = np.linalg.norm(p64, axis=-1) * np.linalg.norm(q64, axis=-1)
    err = np.abs(np.array(Q.multiply(p, q), np.float64) - ref).max(-1) / scale
    assert err.max() <= 2 * tol


def test_algebra_laws(dtype, tol):
    p, p64 = cast(general_quats(500, 3), dtype)
    q, q64 = cast(general_quats(500, 4), dtype)
    r, r64 = cast(general_quats(500, 5), dtype)
    size = (np.linalg.norm(p64, axis=-1) * np.linalg.norm(q64, axis=-1))[:, None]
    size3 = size * np.linalg.norm(r64, axis=-1)[:, None]
    # Associativity.
    lhs = Q.multiply(Q.multiply(p, q), r)
    rhs = Q.multiply(p, Q.multiply(q, r))
    assert np.abs(np.array(lhs - rhs, np.float64) / size3).max() <= 4 * tol
    # Non-commutativity: pq - qp = (0, 2 p x q).
    comm = np.array(Q.multiply(p, q) - Q.multiply(q, p), np.float64)
    ref = np.concatenate([np.zeros((500, 1)), 2 * np.cross(p64[:, 1:], q64[:, 1:])], -1)
    assert np.abs(comm - ref).max() / size.max() <= 4 * tol
    assert np.abs(ref).max() > 0.1
    # |pq| = |p||q|.
    n_pq = np.array(Q.norm(Q.multiply(p, q)), np.float64)
    np.testing.assert_allclose(n_pq, size[:, 0], rtol=4 * tol)
    # Conjugate of a product.
    lhs = Q.conjugate(Q.multiply(p, q))
    rhs = Q.multiply(Q.conjugate(q), Q.conjugate(p))
    assert np.abs(np.array(lhs - rhs, np.float64) / size).max() <= 2 * tol
    # q q^-1 = q^-1 q = 1.
    one = np.broadcast_to(BASIS["1"], (500, 4))
    inv = Q.inverse(q)
    np.testing.assert_allclose(np.array(Q.multiply(q, inv), np.float64), one, atol=4 * tol)
    np.testing.assert_allclose(np.array(Q.multiply(inv, q), np.float64), one, atol=4 * tol)


def test_conjugate_inverse_norm_normalize(dtype, tol):
    q, q64 = cast(general_quats(200, 6), dtype)
    n64 = np.linalg.norm(q64, axis=-1)
    np.testing.assert_array_equal(np.array(Q.conjugate(q)), np_conj(q64).astype(dtype))
    np.testing.assert_allclose(np.array(Q.norm(q), np.float64), n64, rtol=tol)
    np.testing.assert_allclose(
        np.array(Q.normalize(q), np.float64), q64 / n64[:, None], atol=2 * tol
    )
    np.testing.assert_allclose(
        np.array(Q.inverse(q), np.float64) * n64[:, None] ** 2, np_conj(q64), atol=4 * tol
    )


def test_identity(dtype):
    e = Q.identity((2, 3), dtype)
    assert e.shape == (2, 3, 4) and e.dtype == dtype
    np.testing.assert_array_equal(np.array(e), np.broadcast_to(BASIS["1"], (2, 3, 4)))
    q, _ = cast(random_quats(5), dtype)
    np.testing.assert_array_equal(np.array(Q.multiply(Q.identity((), dtype), q)), q)
    assert Q.identity().dtype == jnp.zeros((), dtype=float).dtype


# ---------------------------------------------------------------------------
# exp / log of the algebra
# ---------------------------------------------------------------------------


def test_exp_against_power_series(dtype, tol):
    q64 = 0.8 * general_quats(300, 7)
    q, q64 = cast(q64, dtype)
    ref = np_exp_series(q64)
    err = np.abs(np.array(Q.exp(q), np.float64) - ref).max(-1) / np.linalg.norm(ref, axis=-1)
    assert err.max() <= 4 * tol


def test_exp_of_half_rotvec_is_from_rotvec(dtype, tol):
    w, w64 = cast(edge_rotvecs(dtype), dtype)
    pure = jnp.concatenate([jnp.zeros_like(w[:, :1]), 0.5 * w], -1)
    ref = Rotation.from_rotvec(w64).as_quat(scalar_first=True)
    assert np.abs(np.array(Q.exp(pure), np.float64) - ref).max() <= 2 * tol
    assert np.abs(np.array(Q.from_rotvec(w), np.float64) - ref).max() <= 2 * tol


def test_log_inverts_exp(dtype, tol):
    # |v| < pi: log is the exact inverse of exp.
    q64 = general_quats(300, 8)
    q64[:, 1:] *= 3.0 / np.maximum(np.linalg.norm(q64[:, 1:], axis=-1, keepdims=True), 3.0)
    x, x64 = cast(q64, dtype)
    e64 = np_exp_series(x64)
    e, e64 = cast(e64, dtype)
    got = np.array(Q.log(e), np.float64)
    # Condition: near |v| = pi the axis of exp(q) is ill-determined.
    assert np.abs(got - x64).max() <= 20 * tol
    # exp(log(q)) = q for any non-zero q.
    g, g64 = cast(general_quats(300, 9), dtype)
    back = np.array(Q.exp(Q.log(g)), np.float64)
    err = np.abs(back - g64).max(-1) / np.linalg.norm(g64, axis=-1)
    assert err.max() <= 8 * tol


def test_log_special_values(dtype):
    got = np.array(Q.log(jnp.array([[1, 0, 0, 0], [-2, 0, 0, 0], [0, 0, 3, 0]], dtype)))
    ref = [[0, 0, 0, 0], [np.log(2), np.pi, 0, 0], [np.log(3), 0, np.pi / 2, 0]]
    np.testing.assert_allclose(got, ref, rtol=1e-6)
    assert_finite(got)


def test_exp_log_gradients_at_zero_vector_part():
    points = [[0.3, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.2, 1e-9, 0.0, -1e-9], [0.5, 1, 2, 3]]
    check_grads(Q.exp, points)
    check_grads(Q.log, points)


# ---------------------------------------------------------------------------
# Conversions against scipy float64
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("corpus", ["random", "edge"])
def test_to_matrix_against_scipy(corpus, dtype, tol):
    q64 = random_quats(1000) if corpus == "random" else edge_quats(dtype)
    q, q64 = cast(q64, dtype)
    got = Q.to_matrix(q)
    assert got.dtype == dtype
    ref = sp_rot(q64).as_matrix()
    assert np.abs(np.array(got, np.float64) - ref).max() <= 2 * tol


@pytest.mark.parametrize("corpus", ["random", "edge", "pi"])
def test_from_matrix_against_scipy(corpus, dtype, tol):
    if corpus == "random":
        R64 = random_rotations(1000)
    elif corpus == "edge":
        R64 = Rotation.from_rotvec(edge_rotvecs(dtype)).as_matrix()
    else:
        R64 = np.concatenate([pi_rotations(100), conjugated_pi_rotations(100)])
    R, R64 = cast(R64, dtype)
    got = Q.from_matrix(R)
    assert got.dtype == dtype
    got64 = np.array(got, np.float64)
    assert np.all(got64[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(got64, axis=-1), 1.0, atol=tol)
    assert sign_blind_err(got64, scipy_quat(R64)).max() <= 2 * tol


def test_from_matrix_slightly_non_orthogonal():
    """The documented result: within about |E| of the nearest rotation's quaternion."""
    R0 = random_rotations(500, seed=3)
    E = 1e-5 * rng(4).normal(size=R0.shape)
    R = R0 + E
    u, _, vt = np.linalg.svd(R)
    nearest = u @ vt  # det stays +1 for so small a perturbation
    got = np.array(Q.from_matrix(jnp.array(R)))
    np.testing.assert_allclose(np.linalg.norm(got, axis=-1), 1.0, atol=1e-14)
    err = sign_blind_err(got, scipy_quat(nearest))
    assert err.max() <= np.abs(E).max() * 3


@pytest.mark.parametrize("corpus", ["random", "edge"])
def test_from_rotvec_against_scipy(corpus, dtype, tol):
    w64 = Rotation.random(1000, random_state=5).as_rotvec() if corpus == "random" else None
    if corpus == "edge":
        w64 = edge_rotvecs(dtype)
    w, w64 = cast(w64, dtype)
    got = np.array(Q.from_rotvec(w), np.float64)
    ref = Rotation.from_rotvec(w64).as_quat(scalar_first=True)
    assert np.abs(got - ref).max() <= 2 * tol


@pytest.mark.parametrize("corpus", ["random", "edge"])
def test_to_rotvec_against_scipy(corpus, dtype, tol):
    q64 = random_quats(1000, 6) if corpus == "random" else edge_quats(dtype)
    q, q64 = cast(q64, dtype)
    got = np.array(Q.to_rotvec(q), np.float64)
    ref = sp_rot(q64).as_rotvec()
    theta = np.linalg.norm(got, axis=-1)
    assert np.all(theta <= np.pi * (1 + tol))
    # Away from pi the vector itself; near pi (w = +-0 ambiguity) the rotation.
    far = np.linalg.norm(ref, axis=-1) < np.pi - 1e-3
    assert np.abs(got[far] - ref[far]).max() <= 4 * tol
    near_err = (Rotation.from_rotvec(got).inv() * Rotation.from_rotvec(ref)).magnitude()
    assert near_err.max() <= 4 * tol


def test_to_rotvec_at_exact_pi_and_w_minus_one():
    q = jnp.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [-1.0, 1e-12, 0.0, 0.0]])
    got = np.array(Q.to_rotvec(q))
    np.testing.assert_allclose(got, [[0, np.pi, 0], [0, 0, 0], [-2e-12, 0, 0]], atol=1e-15)


@pytest.mark.parametrize("corpus", ["random", "edge"])
def test_apply_against_scipy(corpus, dtype, tol):
    q64 = random_quats(1000, 7) if corpus == "random" else edge_quats(dtype)
    q, q64 = cast(q64, dtype)
    v, v64 = cast(rng(8).normal(size=(len(q64), 3)), dtype)
    got = np.array(Q.apply(q, v), np.float64)
    ref = sp_rot(q64).apply(v64)
    err = np.abs(got - ref).max(-1) / np.linalg.norm(v64, axis=-1)
    assert err.max() <= 4 * tol


def test_canonicalize_against_scipy(dtype):
    q64 = np.concatenate(
        [
            random_quats(100, 9),
            [[0, 0, -1, 0], [0, -0.6, 0.8, 0], [0, 0, 0, -1], [0, 0, 0, 1], [-0.0, 0, 1, 0]],
        ]
    )
    q64 = np.concatenate([q64, -q64])
    q, q64 = cast(q64, dtype)
    ref = sp_rot(q64).as_quat(canonical=True, scalar_first=True)
    got = np.array(Q.canonicalize(q), np.float64)
    np.testing.assert_allclose(got, ref, atol=1e-6 if dtype == np.float32 else 1e-15)


def test_xyzw_against_scipy(dtype):
    q, q64 = cast(random_quats(50, 10), dtype)
    xyzw = Q.to_xyzw(q)
    np.testing.assert_allclose(
        np.array(xyzw, np.float64),
        sp_rot(q64).as_quat(),
        atol=1e-6 if dtype == np.float32 else 1e-15,
    )
    np.testing.assert_array_equal(np.array(Q.from_xyzw(xyzw)), np.array(q))


# ---------------------------------------------------------------------------
# Homomorphism, double cover, non-unit policy
# ---------------------------------------------------------------------------


def test_homomorphism(dtype, tol):
    p, _ = cast(random_quats(500, 11), dtype)
    q, _ = cast(random_quats(500, 12), dtype)
    v, _ = cast(rng(13).normal(size=(500, 3)), dtype)
    Rp = np.array(Q.to_matrix(p), np.float64)
    Rq = np.array(Q.to_matrix(q), np.float64)
    Rpq = np.array(Q.to_matrix(Q.multiply(p, q)), np.float64)
    assert np.abs(Rpq - Rp @ Rq).max() <= 4 * tol
    Rv = np.einsum("nij,nj->ni", Rq, np.array(v, np.float64))
    assert np.abs(np.array(Q.apply(q, v), np.float64) - Rv).max() <= 8 * tol
    back = np.array(Q.from_matrix(Q.to_matrix(q)), np.float64)
    assert sign_blind_err(back, np.array(q, np.float64)).max() <= 4 * tol


def test_matrix_log_matches_quaternion_route(dtype, tol):
    R64 = np.concatenate([random_rotations(300, 14), conjugated_pi_rotations(50, 15)])
    R, R64 = cast(R64, dtype)
    a = np.array(so3.log(R), np.float64)
    b = np.array(Q.to_rotvec(Q.from_matrix(R)), np.float64)
    # Up to the pi ambiguity: compare the rotations, then the vectors away from pi.
    assert (Rotation.from_rotvec(a).inv() * Rotation.from_rotvec(b)).magnitude().max() <= 4 * tol
    ref = Rotation.from_matrix(R64).as_rotvec()
    far = np.linalg.norm(ref, axis=-1) < np.pi - 1e-3
    assert np.abs(b[far] - ref[far]).max() <= 4 * tol


def test_double_cover(dtype):
    q, _ = cast(random_quats(200, 16), dtype)
    v, _ = cast(rng(17).normal(size=(200, 3)), dtype)
    atol = 1e-6 if dtype == np.float32 else 1e-14
    np.testing.assert_allclose(Q.to_matrix(-q), Q.to_matrix(q), atol=atol)
    np.testing.assert_allclose(Q.apply(-q, v), Q.apply(q, v), atol=4 * atol)
    np.testing.assert_allclose(Q.to_rotvec(-q), Q.to_rotvec(q), atol=4 * atol)
    np.testing.assert_allclose(Q.distance(q, -q), 0.0, atol=atol)


@pytest.mark.parametrize("scale", [1e-3, 0.5, 7.0])
def test_non_unit_policy(scale, dtype, tol):
    """to_matrix and apply rotate by q/|q|; to_rotvec, distance and slerp are scale-blind."""
    q, q64 = cast(random_quats(300, 18), dtype)
    qs = (scale * q).astype(dtype)
    v, v64 = cast(rng(19).normal(size=(300, 3)), dtype)
    R = np.array(Q.to_matrix(qs), np.float64)
    np.testing.assert_allclose(
        R.swapaxes(-1, -2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=4 * tol
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=4 * tol)
    assert np.abs(R - sp_rot(q64).as_matrix()).max() <= 4 * tol
    out = np.array(Q.apply(qs, v), np.float64)
    assert np.abs(out - sp_rot(q64).apply(v64)).max() <= 8 * tol
    np.testing.assert_allclose(
        np.linalg.norm(out, axis=-1), np.linalg.norm(v64, axis=-1), rtol=4 * tol
    )
    np.testing.assert_allclose(Q.to_rotvec(qs), Q.to_rotvec(q), atol=8 * tol)
    p, _ = cast(random_quats(300, 20), dtype)
    np.testing.assert_allclose(Q.distance(qs, p), Q.distance(q, p), atol=8 * tol)
    s = np.array(Q.slerp(qs, (3.0 * p).astype(dtype), jnp.array(0.3, dtype)), np.float64)
    np.testing.assert_allclose(np.linalg.norm(s, axis=-1), 1.0, atol=4 * tol)


# ---------------------------------------------------------------------------
# slerp and distance
# ---------------------------------------------------------------------------


def test_slerp_against_scipy(dtype, tol):
    slerp = jax.jit(Q.slerp)
    n = 40
    q0, q064 = cast(random_quats(n, 21), dtype)
    q1, q164 = cast(random_quats(n, 22), dtype)
    ts = np.linspace(0.0, 1.0, 11)
    got = np.array(slerp(q0[:, None], q1[:, None], jnp.array(ts, dtype)), np.float64)
    assert got.shape == (n, 11, 4)
    for i in range(n):
        key = Rotation.from_quat(np.stack([q064[i], q164[i]]), scalar_first=True)
        ref = Slerp([0.0, 1.0], key)(ts).as_quat(scalar_first=True)
        assert sign_blind_err(got[i], ref).max() <= 8 * tol


def test_slerp_endpoints_extrapolation_and_shortest_path(dtype, tol):
    slerp = jax.jit(Q.slerp)
    q0, q064 = cast(random_quats(200, 23), dtype)
    q1, q164 = cast(random_quats(200, 24), dtype)
    ts = jnp.array([-1.5, 0.0, 1.0, 2.5], dtype)
    got = np.array(slerp(q0[:, None], q1[:, None], ts), np.float64)
    # Closed form of the shortest path: R0 exp(t log(R0^T R1)).
    rel = (sp_rot(q064).inv() * sp_rot(q164)).as_rotvec()
    for k, t in enumerate(np.array(ts, np.float64)):
        ref = sp_rot(q064) * Rotation.from_rotvec(t * rel)
        assert rot_angle_between(got[:, k], ref.as_quat(scalar_first=True)).max() <= 16 * tol
    # t = 0 gives q0; t = 1 gives +-q1, the sign on the side of q0.
    assert np.abs(got[:, 1] - q064 / np.linalg.norm(q064, axis=-1, keepdims=True)).max() <= 2 * tol
    assert sign_blind_err(got[:, 2], q164).max() <= 4 * tol
    assert np.all(np.sum(got[:, 2] * q064, -1) >= 0)
    # -q1 is the same endpoint: same path.
    flipped = np.array(slerp(q0[:, None], -q1[:, None], ts), np.float64)
    np.testing.assert_allclose(flipped, got, atol=8 * tol)


def test_slerp_nearly_equal_and_antipodal(dtype, tol):
    slerp = jax.jit(Q.slerp)
    q0, q064 = cast(random_quats(50, 25), dtype)
    axes = random_unit_vectors(50, 26)
    ts = jnp.array([-0.5, 0.0, 0.3, 1.0, 2.0], dtype)
    for delta in (0.0, 1e-12, 1e-7):
        q164 = (sp_rot(q064) * Rotation.from_rotvec(delta * axes)).as_quat(scalar_first=True)
        q1 = jnp.array(q164, dtype)
        got = np.array(slerp(q0[:, None], q1[:, None], ts), np.float64)
        assert_finite(got, "slerp of nearly equal endpoints")
        for k, t in enumerate(np.array(ts, np.float64)):
            ref = (sp_rot(q064) * Rotation.from_rotvec(t * delta * axes)).as_quat(scalar_first=True)
            assert sign_blind_err(got[:, k], ref).max() <= 4 * tol
    anti = np.array(slerp(q0[:, None], -q0[:, None], ts), np.float64)
    assert_finite(anti, "slerp of antipodes")
    assert sign_blind_err(anti, np.broadcast_to(q064[:, None], anti.shape)).max() <= 4 * tol


def test_slerp_broadcasts_over_t(dtype):
    slerp = jax.jit(Q.slerp)
    q0, q1 = (jnp.array(x, dtype) for x in random_quats(2, 27))
    ts = jnp.linspace(0.0, 1.0, 7, dtype=dtype)
    got = slerp(q0, q1, ts)
    assert got.shape == (7, 4) and got.dtype == dtype
    one_by_one = np.stack([np.array(slerp(q0, q1, t)) for t in ts])
    np.testing.assert_allclose(np.array(got), one_by_one, atol=1e-6, rtol=0)


def test_distance_against_scipy(dtype, tol):
    q0, q064 = cast(random_quats(1000, 28), dtype)
    q1, q164 = cast(random_quats(1000, 29), dtype)
    got = np.array(Q.distance(q0, q1), np.float64)
    np.testing.assert_allclose(got, rot_angle_between(q064, q164), atol=4 * tol)
    assert np.all((got >= 0) & (got <= np.pi))
    # Blind to the sign of either input.
    np.testing.assert_array_equal(np.array(Q.distance(-q0, q1)), got.astype(dtype))
    np.testing.assert_array_equal(np.array(Q.distance(q0, -q1)), got.astype(dtype))


def test_distance_tiny_and_near_pi():
    q064 = random_quats(100, 30)
    axes = random_unit_vectors(100, 31)
    for angle in (1e-12, 1e-9, 1e-6, np.pi - 1e-6, np.pi):
        q164 = (sp_rot(q064) * Rotation.from_rotvec(angle * axes)).as_quat(scalar_first=True)
        got = np.array(Q.distance(jnp.array(q064), jnp.array(q164)))
        # An arccos of q0.q1 would be off by ~1e-8 here.
        np.testing.assert_allclose(got, angle, atol=2e-15 * max(1.0, angle), rtol=0)


# ---------------------------------------------------------------------------
# random
# ---------------------------------------------------------------------------


def test_random_reproducible_unit_haar(dtype):
    key = jax.random.key(7)
    q = Q.random(key, (20000,), dtype)
    assert q.shape == (20000, 4) and q.dtype == dtype
    np.testing.assert_array_equal(np.array(q), np.array(Q.random(key, (20000,), dtype)))
    assert not np.array_equal(np.array(q), np.array(Q.random(jax.random.key(8), (20000,), dtype)))
    q64 = np.array(q, np.float64)
    np.testing.assert_allclose(np.linalg.norm(q64, axis=-1), 1.0, atol=1e-6)
    # Haar measure: angle density (1 - cos t) / pi, CDF (t - sin t) / pi; axis uniform on S^2;
    # the same rotations seen from a fixed random frame have the same law.
    rot = sp_rot(q64)
    for r in (rot, Rotation.from_quat([0.3, -0.5, 0.1, 0.8]) * rot):
        angle = r.magnitude()
        p = stats.kstest(angle, lambda t: (t - np.sin(t)) / np.pi).pvalue
        assert p > 1e-3, p
        axis_z = r.as_rotvec()[:, 2] / angle
        assert stats.kstest(axis_z, stats.uniform(-1, 2).cdf).pvalue > 1e-3


# ---------------------------------------------------------------------------
# Gradients (float64, finite differences)
# ---------------------------------------------------------------------------


def test_rotvec_gradients_at_zero_and_pi():
    n = random_unit_vectors(1, 32)[0]
    angles = (0.0, 1e-9, 1e-4, 1.0, np.pi - 1e-6, np.pi)
    check_grads(Q.from_rotvec, [a * n for a in angles])
    # to_rotvec at the identity and near 180 degrees on the w > 0 side (at w = 0 exactly
    # the representative with w >= 0 flips, so only finiteness is asked there).
    points = [[1.0, 0, 0, 0], [1.0, 1e-9, 0, -1e-9], [0.6, 0.0, 0.8, 0.0], [1e-4, *n]]
    check_grads(Q.to_rotvec, points, h=1e-7)
    jac = jax.jacrev(Q.to_rotvec)(jnp.asarray(np.concatenate([[0.0], n])))
    assert_finite(jac, "to_rotvec jacobian at pi")


def test_matrix_gradients_at_identity_and_pi():
    n = random_unit_vectors(1, 33)[0]
    near_pi = Rotation.from_rotvec((np.pi - 1e-4) * n).as_matrix()
    check_grads(Q.from_matrix, [np.eye(3), near_pi, random_rotations(1, 34)[0]], h=1e-7)
    at_pi = jnp.asarray(np.stack([pi_rotations(1, 33)[0], np.diag([1.0, -1.0, -1.0])]))
    jf = jax.jit(jax.vmap(jax.jacfwd(Q.from_matrix)))(at_pi)
    jr = jax.jit(jax.vmap(jax.jacrev(Q.from_matrix)))(at_pi)
    assert_finite((jf, jr), "from_matrix jacobian at pi")
    np.testing.assert_allclose(jf, jr, atol=1e-12)
    v = jnp.asarray([0.3, -1.0, 2.0])

    def matrix_and_apply(q):
        return jnp.concatenate([Q.to_matrix(q).reshape(9), Q.apply(q, v)])

    check_grads(matrix_and_apply, [[1.0, 0, 0, 0], [0.0, 1, 0, 0], random_quats(1, 35)[0]])


def test_slerp_gradients():
    """In q0, q1 and t at t in {0, 1, 0.4}, for equal, nearly equal and distant endpoints."""
    q0 = random_quats(1, 36)[0]
    axis = random_unit_vectors(1, 37)[0]
    points = []
    for delta in (0.0, 1e-9, 0.5, 3.0):
        q1 = (sp_rot(q0) * Rotation.from_rotvec(delta * axis)).as_quat(scalar_first=True)[0]
        points += [np.concatenate([q0, q1, [t]]) for t in (0.0, 1.0, 0.4)]
    check_grads(lambda x: Q.slerp(x[:4], x[4:8], x[8]), points)


def test_distance_and_algebra_gradients():
    p, q = random_quats(2, 38)
    check_grads(lambda a: Q.distance(a, jnp.asarray(q)), [p])
    g = jax.grad(lambda a: Q.distance(a, p))(jnp.asarray(p))
    assert_finite(g, "distance gradient at q0 = q1")
    g = general_quats(2, 39)

    def algebra(a):
        b = jnp.asarray(g[1])
        return jnp.concatenate([Q.multiply(a, b), Q.inverse(a), Q.normalize(a), Q.norm(a)[None]])

    check_grads(algebra, [g[0], g[1]])
    assert_finite(jax.grad(Q.norm)(jnp.zeros(4)), "norm gradient at 0")


def test_second_derivatives_finite_at_singular_points():
    n = random_unit_vectors(1, 46)[0]
    q0 = random_quats(1, 47)[0]
    cases = [
        (Q.from_rotvec, [np.zeros(3), np.pi * n]),
        (Q.to_rotvec, [[1.0, 0, 0, 0], [0.0, *n]]),
        (Q.exp, [[0.5, 0, 0, 0]]),
        (Q.log, [[1.0, 0, 0, 0]]),
        (lambda x: Q.slerp(x[:4], x[4:8], x[8]), [np.concatenate([q0, q0, [t]]) for t in (0, 1)]),
    ]
    for fn, points in cases:
        hess = jax.jit(jax.vmap(jax.hessian(fn)))(jnp.asarray(np.stack(points), jnp.float64))
        assert_finite(hess, "second derivatives")
    # d^2/dw^2 of from_rotvec at 0 along e_x: w-entry -1/4 (cos(t/2)), others 0.
    hess = np.array(jax.hessian(Q.from_rotvec)(jnp.zeros(3)))
    np.testing.assert_allclose(hess[0], -0.25 * np.eye(3), atol=1e-12)
    np.testing.assert_allclose(hess[1:], 0.0, atol=1e-12)


# ---------------------------------------------------------------------------
# Transforms, shapes, dtypes, errors
# ---------------------------------------------------------------------------

_q = random_quats(6, 40)
_p = random_quats(6, 41)
_v = rng(42).normal(size=(6, 3))
_w = Rotation.from_quat(_q, scalar_first=True).as_rotvec()
_R = Rotation.from_quat(_q, scalar_first=True).as_matrix()
_t = np.linspace(-0.5, 1.5, 6)

CASES = {
    "multiply": (Q.multiply, (_q, _p), (4, 4)),
    "conjugate": (Q.conjugate, (_q,), (4,)),
    "inverse": (Q.inverse, (_q,), (4,)),
    "norm": (Q.norm, (_q,), (4,)),
    "normalize": (Q.normalize, (_q,), (4,)),
    "exp": (Q.exp, (_q,), (4,)),
    "log": (Q.log, (_q,), (4,)),
    "apply": (Q.apply, (_q, _v), (4, 3)),
    "to_matrix": (Q.to_matrix, (_q,), (4,)),
    "from_matrix": (Q.from_matrix, (_R,), ((3, 3),)),
    "from_rotvec": (Q.from_rotvec, (_w,), (3,)),
    "to_rotvec": (Q.to_rotvec, (_q,), (4,)),
    "canonicalize": (Q.canonicalize, (_q,), (4,)),
    "from_xyzw": (Q.from_xyzw, (_q,), (4,)),
    "to_xyzw": (Q.to_xyzw, (_q,), (4,)),
    "slerp": (Q.slerp, (_q, _p, _t), (4, 4, ())),
    "distance": (Q.distance, (_q, _p), (4, 4)),
}


def _core(shape):
    return shape if isinstance(shape, tuple) else (shape,)


@pytest.mark.parametrize("name", sorted(CASES))
def test_jit_vmap(name):
    fn, args, _ = CASES[name]
    check_transforms(fn, *(jnp.array(a) for a in args), atol=1e-14)


@pytest.mark.parametrize("batch", BATCH_SHAPES, ids=str)
@pytest.mark.parametrize("name", sorted(CASES))
def test_batch_shapes(name, batch):
    fn, args, _ = CASES[name]
    ref = fn(*(jnp.array(a[0]) for a in args))
    # First argument batched, the rest unbatched: explicit broadcasting under "raise".
    first = np.broadcast_to(args[0][0], batch + np.shape(args[0][0]))
    rest = [jnp.array(a[0]) for a in args[1:]]
    got = fn(jnp.array(first), *rest)
    assert got.shape == batch + ref.shape
    np.testing.assert_allclose(np.array(got), np.broadcast_to(ref, got.shape), atol=1e-15)


@pytest.mark.parametrize("name", sorted(CASES))
@pytest.mark.parametrize("in_dtype", ["float32", "float64", "float16", "bfloat16", "int32"])
def test_dtypes(name, in_dtype):
    fn, args, _ = CASES[name]
    dt = jnp.dtype(in_dtype)
    if jnp.issubdtype(dt, jnp.integer):
        ints = {"from_matrix": np.eye(3)[None].repeat(6, 0), "from_rotvec": np.ones((6, 3))}
        first = ints.get(name, np.broadcast_to([1, 0, 0, 0], (6, 4)))
        got = fn(jnp.asarray(first, dtype=dt), *(jnp.asarray(a) for a in args[1:]))
        expected = jnp.zeros((), dtype=float).dtype
    else:
        got = fn(*(jnp.asarray(a, dtype=dt) for a in args))
        expected = dt
    assert got.dtype == expected
    assert_finite(got.astype(jnp.float32), f"{name} in {in_dtype}")


@pytest.mark.parametrize("name", sorted(CASES))
def test_shape_errors(name):
    fn, args, cores = CASES[name]
    for k, core in enumerate(cores):
        core = _core(core)
        if core == ():
            continue
        bad = list(jnp.array(a[0]) for a in args)
        wrong = tuple(n + 1 for n in core)
        bad[k] = jnp.zeros(wrong)
        with pytest.raises(ValueError) as err:
            fn(*bad)
        msg = str(err.value)
        assert f"so3jax.quat.{name}" in msg
        assert f"(..., {', '.join(map(str, core))})" in msg
        assert str(wrong) in msg


@pytest.mark.parametrize("name", sorted(CASES))
def test_nan_in_nan_out(name):
    fn, args, _ = CASES[name]
    bad = [np.array(a, copy=True) for a in args]
    bad[0][0] = np.nan
    out = np.array(fn(*(jnp.array(a) for a in bad)))
    assert np.any(np.isnan(out[0]))
    assert np.all(np.isfinite(out[1:]))


def test_random_dtypes():
    for dt in (jnp.float16, jnp.bfloat16, jnp.float32, jnp.float64):
        q = Q.random(jax.random.key(0), (3,), dt)
        assert q.dtype == dt
        assert_finite(q.astype(jnp.float32))


# ---------------------------------------------------------------------------
# The XLA fusion trap: chains of products inside one jit
# ---------------------------------------------------------------------------


def test_chain_of_50_multiplies_in_one_jit(dtype, tol):
    """Regression: fused elementwise products blow up as 4^n when chained (0.6 s at n = 30)."""
    qs, qs64 = cast(random_quats(5 * 8, 43).reshape(5, 8, 4), dtype)

    def chain(qs, n=50):
        out = qs[0]
        for i in range(1, n):
            out = Q.multiply(out, qs[i % 5])
        return out

    start = time.perf_counter()
    got = np.array(jax.block_until_ready(jax.jit(chain)(qs)), np.float64)
    elapsed = time.perf_counter() - start
    ref = qs64[0]
    for i in range(1, 50):
        ref = np_multiply(ref, qs64[i % 5])
    assert np.abs(got - ref).max() <= 50 * tol
    assert elapsed < 30.0, elapsed
    if dtype == np.float64:
        grad = jax.jit(jax.grad(lambda qs: jnp.sum(chain(qs, 10)[..., 1])))(qs)
        fd = (chain(qs.at[2, 0, 3].add(1e-6), 10) - chain(qs.at[2, 0, 3].add(-1e-6), 10)) / 2e-6
        np.testing.assert_allclose(grad[2, 0, 3], fd[0, 1] + 0.0, atol=1e-7)


def test_chain_of_applies_and_scan(dtype, tol):
    q, q64 = cast(random_quats(8, 44), dtype)
    v, v64 = cast(rng(45).normal(size=(8, 3)), dtype)

    @jax.jit
    def chain(q, v):
        for _ in range(20):
            v = Q.apply(q, v)
        return v

    def body(x, _):
        return Q.multiply(x, q), None

    ref = v64
    for _ in range(20):
        ref = sp_rot(q64).apply(ref)
    got = np.array(chain(q, v), np.float64)
    assert np.abs(got - ref).max() <= 40 * tol * np.abs(v64).max()
    scanned, _ = jax.lax.scan(body, q, None, length=10)
    np.testing.assert_allclose(Q.to_matrix(scanned), (sp_rot(q64) ** 11).as_matrix(), atol=40 * tol)
