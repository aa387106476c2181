"""Modified Rodrigues parameters against scipy float64 (``from_mrp`` / ``as_mrp``), the
shadow-set closed forms, and finite differences.

At 180 degrees a rotation has two MRPs, p and its shadow -p / |p|^2 (= -p at |p| = 1):
where the choice is decided by rounding, values are compared up to that choice and as
rotations.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from so3jax._mrp import (
    compose,
    from_matrix,
    from_quat,
    from_rotvec,
    inverse,
    shadow,
    to_matrix,
    to_quat,
    to_rotvec,
)

from helpers import (
    BATCH_SHAPES,
    as_np64,
    assert_finite,
    check_transforms,
    conjugated_pi_rotations,
    edge_rotvecs,
    pi_rotations,
    random_rotations,
    random_unit_vectors,
    rng,
)

# Beyond this distance from |p| = 1 the MRP in the shadow set is unambiguous.
MARGIN = {np.dtype(np.float32): 1e-4, np.dtype(np.float64): 1e-9}
LARGEST = {np.dtype(np.float32): 1e30, np.dtype(np.float64): 1e150}

# ---------------------------------------------------------------------------
# Oracles and comparisons (numpy / scipy float64)
# ---------------------------------------------------------------------------


def np_shadow(p):
    p = np.asarray(p, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return -p / np.sum(p * p, -1, keepdims=True)


def mrp_err(p, p_ref):
    """Distance of p to the nearer of the two MRPs {p_ref, shadow(p_ref)}, per row."""
    p, p_ref = as_np64(p), as_np64(p_ref)
    direct = np.abs(p - p_ref).max(-1)
    with np.errstate(invalid="ignore"):
        other = np.abs(p - np_shadow(p_ref)).max(-1)
    return np.fmin(direct, other)


def check_mrps(p, p_ref, dtype, tol):
    """p is an MRP of p_ref's rotation in the shadow set; equal to p_ref away from |p| = 1."""
    p, p_ref = as_np64(p), as_np64(p_ref)
    assert np.all(np.linalg.norm(p, axis=-1) <= 1.0 + 4 * np.finfo(dtype).eps)
    assert mrp_err(p, p_ref).max() <= tol
    clear = np.linalg.norm(p_ref, axis=-1) < 1.0 - MARGIN[dtype]
    assert np.abs(p - p_ref)[clear].max() <= tol
    angle = (Rotation.from_mrp(p).inv() * Rotation.from_mrp(p_ref)).magnitude()
    assert angle.max() <= 4 * tol


def sp_random(n, seed):
    """Haar-random rotations from scipy (an independent generator)."""
    return Rotation.random(n, rng=np.random.default_rng(seed))


def ref_mrp(R):
    return Rotation.from_matrix(as_np64(R)).as_mrp()


def rotation_corpus(dtype):
    """float64 rotations: random, identity, tiny angles, 180 degrees (exact and conjugated,
    about coordinate and random axes), 180 degrees - 1e-7, and |p| = 1 - 1e-9."""
    axes = np.concatenate([np.eye(3), random_unit_vectors(4, 3)])
    near = [np.pi - 1e-7, np.pi - 1e-3, 4 * np.arctan(1 - 1e-9), 1e-8, 2e-8]
    w = np.concatenate([edge_rotvecs(dtype), (np.array(near)[:, None, None] * axes).reshape(-1, 3)])
    coord_pi = np.array([np.diag(d) for d in ([1.0, -1, -1], [-1.0, 1, -1], [-1.0, -1, 1])])
    return np.concatenate(
        [
            random_rotations(300, seed=1),
            np.eye(3)[None],
            Rotation.from_rotvec(w).as_matrix(),
            coord_pi,
            pi_rotations(20, seed=2),
            conjugated_pi_rotations(20, seed=3),
        ]
    )


def mrp_corpus(dtype):
    """MRPs of every norm: the shadow set, |p| = 1 exactly, their shadows, tiny and huge."""
    p = ref_mrp(rotation_corpus(dtype))
    n = random_unit_vectors(40, 4)
    norms = np.logspace(-30, np.log10(LARGEST[dtype]), 40)
    big = p[np.linalg.norm(p, axis=-1) > 1e-3]
    return np.concatenate([p, np_shadow(big), n, norms[:, None] * n, np.zeros((1, 3))])


def cast(x, dtype):
    """Round to dtype: the jax array and the float64 value it holds."""
    x = np.asarray(x).astype(dtype)
    return jnp.asarray(x), x.astype(np.float64)


# ---------------------------------------------------------------------------
# Values against scipy
# ---------------------------------------------------------------------------


def test_from_matrix_against_scipy(dtype, tol):
    R64 = rotation_corpus(dtype)
    p = jax.jit(from_matrix)(jnp.asarray(R64, dtype))
    assert p.dtype == dtype
    check_mrps(p, ref_mrp(R64), dtype, tol)


def test_from_matrix_at_180_degrees_is_documented_choice():
    n = np.concatenate([np.eye(3), random_unit_vectors(10, 5), [[0.6, -0.8, 0.0]]])
    n = n * np.sign(n[np.arange(len(n)), np.abs(n).argmax(-1)])[:, None]  # largest > 0
    R = 2 * n[:, :, None] * n[:, None, :] - np.eye(3)  # exactly symmetric
    np.testing.assert_allclose(np.asarray(jax.jit(from_matrix)(jnp.asarray(R))), n, atol=1e-15)


def test_to_matrix_against_scipy(dtype, tol):
    p, p64 = cast(mrp_corpus(dtype), dtype)
    R = jax.jit(to_matrix)(p)
    assert R.dtype == dtype
    np.testing.assert_allclose(as_np64(R), Rotation.from_mrp(p64).as_matrix(), atol=tol, rtol=0)


def test_to_matrix_closed_form_and_large_p(dtype, tol):
    # R = I + (8 [p]x^2 + 4 (1 - |p|^2) [p]x) / (1 + |p|^2)^2 (active; the attitude
    # literature's direction cosine matrix is its transpose), evaluated in float64.
    p, p64 = cast(rng(6).normal(size=(50, 3)) * np.logspace(-3, 3, 50)[:, None], dtype)
    K = np.cross(p64[:, None, :], -np.eye(3)[None])  # [p]x
    a = np.sum(p64 * p64, -1)[:, None, None]
    want = np.eye(3) + (8 * K @ K + 4 * (1 - a) * K) / (1 + a) ** 2
    np.testing.assert_allclose(as_np64(jax.jit(to_matrix)(p)), want, atol=tol, rtol=0)
    # Huge |p| is a rotation by 4 atan(1/|p|) about -p: accurate relative to that angle.
    huge, huge64 = cast(random_unit_vectors(4, 7) * LARGEST[dtype], dtype)
    R = as_np64(jax.jit(to_matrix)(huge))
    skew = 0.5 * (R - np.swapaxes(R, -1, -2))
    w = np.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], -1)
    np.testing.assert_allclose(w, np_shadow(huge64) * 4, rtol=4 * tol, atol=0)


def test_from_quat_and_to_quat_against_scipy(dtype, tol):
    q64 = sp_random(300, 8).as_quat(scalar_first=True)
    edge = Rotation.from_matrix(rotation_corpus(dtype)).as_quat(scalar_first=True)
    w0 = np.concatenate([np.zeros((10, 1)), random_unit_vectors(10, 9)], -1)
    q64 = np.concatenate([q64, -q64, edge, -edge, w0, -w0])
    scale = np.exp(rng(10).uniform(-3, 3, size=(len(q64), 1)))
    q, q_in = cast(q64 * scale, dtype)
    p = jax.jit(from_quat)(q)
    assert p.dtype == dtype
    p_ref = Rotation.from_quat(q_in, scalar_first=True).as_mrp()
    check_mrps(p, p_ref, dtype, tol)
    exact = q_in[:, 0] == 0  # w = 0: v / |v|, the sign of the given q (scipy's rule)
    np.testing.assert_allclose(as_np64(p)[exact], p_ref[exact], atol=tol, rtol=0)

    p, p64 = cast(mrp_corpus(dtype), dtype)
    got = jax.jit(to_quat)(p)
    assert got.dtype == dtype
    got = as_np64(got)
    want = Rotation.from_mrp(p64).as_quat(scalar_first=True)
    assert np.all(got[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(got, axis=-1), 1.0, atol=tol)
    sign_blind = np.minimum(np.abs(got - want).max(-1), np.abs(got + want).max(-1))
    assert sign_blind.max() <= tol
    clear = np.abs(want[:, 0]) > MARGIN[dtype]
    want = want * np.where(want[:, :1] < 0, -1.0, 1.0)
    np.testing.assert_allclose(got[clear], want[clear], atol=tol, rtol=0)


def test_rotvec_against_scipy(dtype, tol):
    theta = np.linspace(0.0, 4 * np.pi, 200)[:, None]
    w64 = np.concatenate([edge_rotvecs(dtype), theta * random_unit_vectors(200, 11)])
    w, w_in = cast(w64, dtype)
    p = jax.jit(from_rotvec)(w)
    assert p.dtype == dtype
    check_mrps(p, Rotation.from_rotvec(w_in).as_mrp(), dtype, tol)

    p, p64 = cast(mrp_corpus(dtype), dtype)
    got = jax.jit(to_rotvec)(p)
    assert got.dtype == dtype
    got = as_np64(got)
    want = Rotation.from_mrp(p64).as_rotvec()
    angle = np.linalg.norm(want, axis=-1, keepdims=True)
    assert np.all(np.linalg.norm(got, axis=-1) <= np.pi * (1 + 4 * np.finfo(dtype).eps))
    with np.errstate(invalid="ignore"):
        other = want - 2 * np.pi * want / angle  # the same rotation at angle pi
    err = np.fmin(np.abs(got - want).max(-1), np.abs(got - other).max(-1))
    assert err.max() <= 4 * tol  # d theta / dp = 4 at p = 0
    clear = angle[:, 0] < np.pi - 4 * MARGIN[dtype]
    np.testing.assert_allclose(got[clear], want[clear], atol=4 * tol, rtol=0)


def compose_corpus(dtype):
    """Pairs of MRPs (float64): random (also |p| > 1), and pairs whose product is near,
    at, or past 180 degrees (about a shared axis and about random axes), or 360."""
    r1 = sp_random(200, 12)
    r2 = sp_random(200, 13)
    p1, p2 = r1.as_mrp(), r2.as_mrp()
    p1[:20], p2[20:40] = np_shadow(p1[:20]), np_shadow(p2[20:40])
    n = random_unit_vectors(8, 14)
    total = np.array([np.pi - 1e-3, np.pi - 1e-7, np.pi, np.pi + 1e-7, np.pi + 1e-3, 3.6])
    split = rng(15).uniform(0.2, 0.8, size=total.size)
    a1 = (total * split)[:, None, None] * n[None]
    a2 = (total * (1 - split))[:, None, None] * n[None]
    q1 = sp_random(len(n), 16)
    target = Rotation.from_rotvec(total[:, None, None] * n[None].repeat(total.size, 0))
    target = target.as_matrix().reshape(-1, 3, 3)
    q1m = np.tile(q1.as_matrix(), (total.size, 1, 1))
    q2m = np.swapaxes(q1m, -1, -2) @ target  # q1 q2 = target
    p1 = np.concatenate(
        [
            p1,
            Rotation.from_rotvec(a1.reshape(-1, 3)).as_mrp(),
            Rotation.from_matrix(q1m).as_mrp(),
            np.eye(3),
            np.eye(3),
            [[1.0, 0, 0]],
        ]
    )
    p2 = np.concatenate(
        [
            p2,
            Rotation.from_rotvec(a2.reshape(-1, 3)).as_mrp(),
            Rotation.from_matrix(q2m).as_mrp(),
            np.eye(3),
            -np.eye(3),
            [[0.0, 0.5, 0]],
        ]
    )
    return p1, p2


def test_compose_against_scipy(dtype, tol):
    a, b = compose_corpus(dtype)
    (p1, p1_in), (p2, p2_in) = cast(a, dtype), cast(b, dtype)
    got = jax.jit(compose)(p1, p2)
    assert got.dtype == dtype
    want = (Rotation.from_mrp(p1_in) * Rotation.from_mrp(p2_in)).as_mrp()
    check_mrps(got, want, dtype, 2 * tol)
    # 180 degrees twice about the same axis: 360, the identity (denominator 1 + ab - 2 p1.p2 = 0).
    np.testing.assert_allclose(as_np64(got[-7:-4]), 0.0, atol=tol)
    # Matches the matrix product of the library's convention (apply p2 first).
    R1, R2, R = (as_np64(R) for R in jax.jit(jax.vmap(to_matrix))(jnp.stack([p1, p2, got])))
    np.testing.assert_allclose(R, R1 @ R2, atol=4 * tol, rtol=0)


def test_compose_broadcasts(dtype, tol):
    a, b = cast(sp_random(4, 17).as_mrp()[:, None, :], dtype)
    c, d = cast(sp_random(5, 18).as_mrp(), dtype)
    got = jax.jit(compose)(a, c)
    assert got.shape == (4, 5, 3) and got.dtype == dtype
    want = (
        Rotation.from_mrp(np.repeat(b, 5, 1).reshape(-1, 3)) * Rotation.from_mrp(np.tile(d, (4, 1)))
    ).as_mrp()
    check_mrps(got.reshape(-1, 3), want, dtype, 2 * tol)


def test_round_trips_inverse_and_shadow(dtype, tol):
    R64 = rotation_corpus(dtype)
    x = mrp_corpus(dtype)
    x, x64 = cast(x[np.abs(x).max(-1) > 0], dtype)
    w = rng(19).normal(size=(100, 3))
    w *= (np.pi - 1e-2) * rng(20).uniform(size=(100, 1)) / np.linalg.norm(w, axis=-1, keepdims=True)
    w_j, w64 = cast(w, dtype)

    @jax.jit
    def trips(R, x, w):
        p = from_matrix(R)
        s = shadow(x)
        return dict(
            p=p,
            R=to_matrix(p),
            R_again=from_matrix(to_matrix(p)),
            via_quat=from_quat(to_quat(p)),
            inv=inverse(p),
            R_inv=to_matrix(inverse(p)),
            identity=compose(p, inverse(p)),
            s=s,
            s_s=shadow(s),
            R_s=to_matrix(s),
            R_x=to_matrix(x),
            w=to_rotvec(from_rotvec(w)),
        )

    out = trips(jnp.asarray(R64, dtype), x, w_j)
    assert all(v.dtype == dtype for v in out.values())
    out = {k: as_np64(v) for k, v in out.items()}
    p = out["p"]
    np.testing.assert_allclose(out["R"], R64, atol=2 * tol, rtol=0)
    assert mrp_err(out["R_again"], p).max() <= 2 * tol
    assert mrp_err(out["via_quat"], p).max() <= 2 * tol
    np.testing.assert_array_equal(out["inv"], -p)
    np.testing.assert_allclose(out["R_inv"], np.swapaxes(R64, -1, -2), atol=2 * tol, rtol=0)
    assert np.abs(out["identity"]).max() <= tol
    # The shadow: -p / |p|^2, an involution, the same rotation; huge and tiny without overflow.
    eps = np.finfo(dtype).eps
    np.testing.assert_allclose(out["s"], np_shadow(x64), rtol=4 * eps, atol=0)
    np.testing.assert_allclose(out["s_s"], x64, rtol=8 * eps, atol=0)
    np.testing.assert_allclose(out["R_s"], out["R_x"], atol=tol, rtol=0)
    np.testing.assert_allclose(out["w"], w64, atol=4 * tol, rtol=0)


def test_sign_choice_is_one_per_rotation_under_jit():
    """Regression: near 180 degrees the choice between the two MRPs (or q and -q) hangs on
    rounding. Inside one jit with each output component used by its own consumer, XLA
    may evaluate a value in several fusions, rounded differently; every component must
    still come from the same choice (a mixed vector is a different rotation)."""
    dt = np.float32
    n = random_unit_vectors(2000, 36)
    delta = rng(37).uniform(-2e-6, 2e-6, size=(2000, 1))
    p = n * (1 + delta)  # |p| within rounding of 1
    w = n * (np.pi + 4 * delta)
    target = Rotation.from_rotvec(w)
    r1 = sp_random(2000, 38)
    a, b = r1.as_mrp(), (r1.inv() * target).as_mrp()  # compose(a, b) near 180 degrees
    q = Rotation.from_mrp(p).as_quat(scalar_first=True)
    R = target.as_matrix()
    inputs = [jnp.asarray(x, dt) for x in (a, b, p, w, q, R)]

    def outputs(a, b, p, w, q, R):
        return [compose(a, b), to_quat(p), to_rotvec(p), from_rotvec(w), from_quat(q),
                from_matrix(R)]  # fmt: skip

    @jax.jit
    def split(*args):  # each component through its own consumer
        return [[o[..., i] * 2.0**i for i in range(o.shape[-1])] for o in outputs(*args)]

    whole = [
        np.stack([np.asarray(c) / 2.0**i for i, c in enumerate(parts)], -1)
        for parts in split(*inputs)
    ]
    as_rot = [
        Rotation.from_mrp(as_np64(whole[0])),
        Rotation.from_quat(as_np64(whole[1]), scalar_first=True),
        Rotation.from_rotvec(as_np64(whole[2])),
        *(Rotation.from_mrp(as_np64(x)) for x in whole[3:]),
    ]
    expected = [target, Rotation.from_mrp(p), Rotation.from_mrp(p), target, Rotation.from_mrp(p),
                target]  # fmt: skip
    for got, want in zip(as_rot, expected, strict=True):
        assert (got.inv() * want).magnitude().max() <= 2e-6


# ---------------------------------------------------------------------------
# Derivatives (float64): jacfwd == jacrev == finite differences
# ---------------------------------------------------------------------------

H = 1e-5


def check_directional(f, points, directions, one_sided, atol=1e-8):
    """J d from jacfwd (and jacrev) against finite differences of f along d.

    Central differences, or where ``one_sided`` the second-order one-sided
    (-3 f(x) + 4 f(x + h d) - f(x + 2 h d)) / (2 h), for points on a branch switch
    (only the side t >= 0 belongs to the branch there).
    """
    X = jnp.asarray(np.asarray(points, np.float64))
    D = jnp.asarray(np.asarray(directions, np.float64))  # (k, m, *x)

    @jax.jit
    def run(X, D):
        paths = X[None, :, None] + H * jnp.arange(-1.0, 3.0).reshape((4,) + (1,) * D.ndim) * D[None]
        fwd, rev = jax.vmap(jax.jacfwd(f))(X), jax.vmap(jax.jacrev(f))(X)
        return fwd, rev, jax.vmap(jax.vmap(jax.vmap(f)))(paths)

    jf, jr, f_paths = (np.asarray(a) for a in run(X, D))
    assert_finite((jf, jr), "jacobians")
    np.testing.assert_allclose(jf, jr, atol=1e-12, rtol=0)
    nx = X.ndim - 1
    jd = np.einsum(
        "k...i,kmi->km...",
        jf.reshape(*jf.shape[: jf.ndim - nx], -1),
        np.asarray(D).reshape(*D.shape[:2], -1),
    )
    back, here, ahead, ahead2 = f_paths
    central = (ahead - back) / (2 * H)
    forward = (-3 * here + 4 * ahead - ahead2) / (2 * H)
    mask = np.asarray(one_sided).reshape((-1,) + (1,) * (central.ndim - 1))
    np.testing.assert_allclose(jd, np.where(mask, forward, central), atol=atol, rtol=0)


def inward(x, k):
    """k directions e_i - 2 x / |x|: each decreases |x| (stays on the |p| <= 1 side)."""
    x = np.asarray(x, np.float64)
    return np.eye(k)[: x.size] - 2 * x / np.linalg.norm(x)


def test_to_matrix_derivatives():
    n = random_unit_vectors(3, 21)
    points = [np.zeros(3), (1 - 1e-9) * n[0], n[1], [1.0, 0, 0], 0.4 * n[2], 3 * n[0], 1e3 * n[1]]
    check_directional(
        lambda p: to_matrix(p).reshape(9),
        points,
        [np.eye(3)] * len(points),
        [False] * 7,
        atol=1e-7,
    )


def test_to_quat_and_to_rotvec_derivatives():
    n = random_unit_vectors(3, 22)
    central = [np.zeros(3), 1e-9 * n[0], 0.5 * n[1], 2.5 * n[2]]
    edge = [(1 - 1e-9) * n[0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]  # at and inside |p| = 1
    points = central + edge
    dirs = [np.eye(3)] * len(central) + [inward(x, 3) for x in edge]
    flags = [False] * len(central) + [True] * len(edge)
    check_directional(to_quat, points, dirs, flags)
    check_directional(to_rotvec, points, dirs, flags)


def test_from_quat_derivatives():
    q = sp_random(2, 23).as_quat(scalar_first=True)
    central = [[1.0, 0, 0, 0], q[0] * np.sign(q[0, 0]), -q[1] * np.sign(q[1, 0]), 2 * q[0]]
    n = random_unit_vectors(1, 24)[0]
    edge = [[0.0, *n], [0.0, 0.0, 1.0, 0.0], [1e-9, *n]]  # w = 0 and w = 1e-9: w grows
    dirs = [np.eye(4)] * len(central) + [np.eye(4) + 2 * np.eye(4)[0]] * len(edge)
    check_directional(from_quat, central + edge, dirs, [False] * 4 + [True] * 3)


def test_from_rotvec_derivatives():
    n = random_unit_vectors(3, 25)
    central = [np.zeros(3), 1e-9 * n[0], 2.0 * n[1], 4.5 * n[2]]
    # pi exactly along e_y (cos(pi / 2) rounds to +0 there), and just inside pi.
    edge = [(np.pi - 1e-12) * n[0], 4 * np.arctan(1 - 1e-9) * n[1], [0.0, np.pi, 0.0]]
    dirs = [np.eye(3)] * len(central) + [inward(x, 3) for x in edge]
    check_directional(from_rotvec, central + edge, dirs, [False] * 4 + [True] * 3)


def test_from_matrix_derivatives():
    """Along R(t) = R0 exp(t [w_k]x); at 180 degrees on the side where the returned MRP
    continues with |p| < 1 (the angle decreases for w_k . p0 < 0)."""
    n = random_unit_vectors(2, 26)
    n = n * np.sign(n[np.arange(2), np.abs(n).argmax(-1)])[:, None]
    p_near = (1 - 1e-9) * n[0]
    R0 = np.stack(
        [
            np.eye(3),
            random_rotations(1, 27)[0],
            Rotation.from_rotvec((np.pi - 1e-3) * n[1]).as_matrix(),
            Rotation.from_mrp(p_near).as_matrix(),
            2 * np.outer(n[1], n[1]) - np.eye(3),
            np.diag([-1.0, 1.0, -1.0]),
        ]
    )
    p0 = [None, None, None, p_near, n[1], np.array([0.0, 1, 0])]
    W = [np.eye(3) if p is None else inward(p, 3) for p in p0]
    flags = [p is not None for p in p0]
    jf = np.asarray(jax.jit(jax.vmap(jax.jacfwd(from_matrix)))(jnp.asarray(R0)))
    jr = np.asarray(jax.jit(jax.vmap(jax.jacrev(from_matrix)))(jnp.asarray(R0)))
    assert_finite((jf, jr), "from_matrix jacobians")
    np.testing.assert_allclose(jf, jr, atol=1e-12, rtol=0)
    hat = np.cross(np.asarray(W)[..., None, :], -np.eye(3))  # (6, 3, 3, 3): [w_k]x
    dR = np.einsum("kij,kmjl->kmil", R0, hat)
    jd = np.einsum("kaij,kmij->kma", jf, dR)
    paths = np.stack(
        [
            R0[:, None]
            @ Rotation.from_rotvec(t * H * np.reshape(W, (-1, 3))).as_matrix().reshape(6, 3, 3, 3)
            for t in (-1, 0, 1, 2)
        ]
    )
    f = as_np64(jax.jit(from_matrix)(jnp.asarray(paths)))
    central = (f[2] - f[0]) / (2 * H)
    forward = (-3 * f[1] + 4 * f[2] - f[3]) / (2 * H)
    want = np.where(np.asarray(flags)[:, None, None], forward, central)
    np.testing.assert_allclose(jd, want, atol=1e-8, rtol=0)


def test_compose_derivatives():
    """In (p1, p2) jointly; at an exact 180-degree product and at |p1| = 1 - 1e-9 on the
    side W = (1 - a)(1 - b) - 4 p1.p2 > 0 (dW/dt > 0 along each direction below)."""
    pair = sp_random(4, 28).as_mrp().reshape(2, 6)
    n = random_unit_vectors(1, 29)[0]
    central = [np.zeros(6), pair[0], pair[1], np.concatenate([n, np.zeros(3)]) * 3]
    e = np.eye(3)
    z = np.zeros(3)
    at_pi = np.array([1.0, 0, 0, 0, 0.5, 0])  # 180 about x times a rotation about y: W = 0
    dirs_pi = [
        np.concatenate(d)
        for d in [
            (-e[0], z),
            (z, -e[0]),
            (-e[1], z),
            (e[2] - e[0], e[2]),
            (z, e[1] - e[0]),
            (z, e[2] - e[0]),
        ]
    ]
    near = np.concatenate([(1 - 1e-9) * n, z])
    dirs_near = [
        np.concatenate(d)
        for d in [
            (inward(n, 3)[0], z),
            (inward(n, 3)[1], z),
            (z, inward(n, 3)[2]),
            (z, e[0] - 2 * n),
            (z, -n),
            (-n, z),
        ]
    ]
    points = central + [at_pi, near]
    dirs = [np.eye(6)] * len(central) + [dirs_pi, dirs_near]
    check_directional(
        lambda x: compose(x[:3], x[3:]), points, dirs, [False] * len(central) + [True] * 2
    )


def test_to_matrix_second_derivatives():
    """Hessian of L(p) = sum(W * R(p)) at 0, |p| = 1 and |p| = 1e3: finite, and at 0 equal to
    8 (W + W^T - 2 tr(W) I), from R = I + 4 [p]x + 8 (p p^T - |p|^2 I) + O(p^3).

    (The other maps are built from the half-angle and arctangent kernels whose second
    derivatives test_quat.py checks through quat.from_rotvec and quat.to_rotvec.)
    """
    n = random_unit_vectors(1, 30)[0]
    W = rng(35).normal(size=(3, 3))
    loss = jax.hessian(lambda p: jnp.sum(jnp.asarray(W) * to_matrix(p)))
    hess = jax.jit(jax.vmap(loss))(jnp.asarray(np.stack([np.zeros(3), n, 1e3 * n])))
    assert_finite(hess, "hessians")
    want = 8 * (W + W.T - 2 * np.trace(W) * np.eye(3))
    np.testing.assert_allclose(np.asarray(hess[0]), want, atol=1e-12)


def test_gradients_finite_on_the_edge_corpus():
    R = jnp.asarray(rotation_corpus(np.float64))
    w = jnp.asarray(rng(31).normal(size=(len(R), 3)))
    g = jax.jit(jax.grad(lambda R: jnp.sum(w * from_matrix(R))))(R)
    assert_finite(g, "from_matrix gradient")
    a, b = (jnp.asarray(x) for x in compose_corpus(np.float64))
    v = jnp.asarray(rng(32).normal(size=a.shape))
    g = jax.jit(jax.grad(lambda a, b: jnp.sum(v * compose(a, b)), argnums=(0, 1)))(a, b)
    assert_finite(g, "compose gradient")


# ---------------------------------------------------------------------------
# Transforms, shapes, dtypes, errors
# ---------------------------------------------------------------------------

_R = random_rotations(6, seed=33)
_p = Rotation.from_matrix(_R).as_mrp()
_p2 = sp_random(6, 34).as_mrp()
_q = Rotation.from_matrix(_R).as_quat(scalar_first=True)
_w = Rotation.from_matrix(_R).as_rotvec()

CASES = {
    "from_matrix": (from_matrix, (_R,), {"R": (3, 3)}),
    "to_matrix": (to_matrix, (_p,), {"p": (3,)}),
    "from_quat": (from_quat, (_q,), {"q": (4,)}),
    "to_quat": (to_quat, (_p,), {"p": (3,)}),
    "from_rotvec": (from_rotvec, (_w,), {"w": (3,)}),
    "to_rotvec": (to_rotvec, (_p,), {"p": (3,)}),
    "compose": (compose, (_p, _p2), {"p1": (3,), "p2": (3,)}),
    "inverse": (inverse, (_p,), {"p": (3,)}),
    "shadow": (shadow, (_p,), {"p": (3,)}),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_shape_errors(name):
    fn, args, cores = CASES[name]
    for k, (arg, core) in enumerate(cores.items()):
        bad = [jnp.asarray(a[0]) for a in args]
        wrong = tuple(n + 1 for n in core)
        bad[k] = jnp.zeros(wrong)
        with pytest.raises(ValueError) as err:
            fn(*bad)
        msg = str(err.value)
        assert f"so3jax.mrp.{name}" in msg and f" {arg} " in msg
        assert f"(..., {', '.join(map(str, core))})" in msg and str(wrong) in msg


@pytest.mark.parametrize("name", sorted(CASES))
def test_nan_in_nan_out(name):
    fn, args, cores = CASES[name]
    clean = np.asarray(fn(*(jnp.asarray(a) for a in args)))
    for k in range(len(cores)):
        bad = [np.array(a, copy=True) for a in args]
        bad[k].reshape(len(bad[k]), -1)[0, 1] = np.nan
        out = np.asarray(fn(*(jnp.asarray(a) for a in bad)))
        assert np.any(np.isnan(out[0]))
        np.testing.assert_array_equal(out[1:], clean[1:])  # nothing leaks to the others


@pytest.mark.parametrize("name", sorted(CASES))
def test_transforms(name):
    fn, args, _ = CASES[name]
    check_transforms(fn, *(jnp.asarray(a) for a in args), atol=1e-14)


@functools.partial(jax.jit, static_argnames="rest_dtype")
def _all_functions(*firsts, rest_dtype=None):
    """Every function on its own first argument (the others from CASES), in one jit."""
    out = {}
    for (name, (fn, args, _)), first in zip(CASES.items(), firsts, strict=True):
        rest = (jnp.asarray(a[0], dtype=rest_dtype) for a in args[1:])
        out[name] = fn(first, *rest)
    return out


@pytest.mark.parametrize("dt", ["float16", "bfloat16", "int32"])
def test_dtypes(dt):
    """Half precision is computed in float32 and cast back; ints give the default float.
    (float32 and float64 are kept by every value test above.)"""
    if dt == "int32":
        ints = {"from_matrix": np.eye(3), "from_quat": np.array([1, 0, 0, 0])}
        firsts = [ints.get(name, np.array([0, 1, 0])) for name in CASES]
        out = _all_functions(*(jnp.asarray(a, dtype=dt) for a in firsts))
        expected = jnp.zeros((), dtype=float).dtype
    else:
        firsts = [args[0] for _, args, _ in CASES.values()]
        out = _all_functions(*(jnp.asarray(a, dtype=dt) for a in firsts), rest_dtype=dt)
        expected = jnp.dtype(dt)
    for name, got in out.items():
        assert got.dtype == expected, name
        assert_finite(got.astype(jnp.float32), f"{name} in {dt}")


@pytest.mark.parametrize("batch", BATCH_SHAPES, ids=str)
def test_batch_shapes(batch):
    """The first argument batched, the others not: explicit broadcasting under "raise"."""
    ref = _all_functions(*(jnp.asarray(args[0][0]) for _, args, _ in CASES.values()))
    firsts = [
        np.broadcast_to(args[0][0], batch + next(iter(cores.values())))
        for _, args, cores in CASES.values()
    ]
    got = _all_functions(*(jnp.asarray(a) for a in firsts))
    for name in CASES:
        assert got[name].shape == batch + ref[name].shape, name
        want = np.broadcast_to(np.asarray(ref[name]), got[name].shape)
        np.testing.assert_allclose(np.asarray(got[name]), want, atol=1e-15)
