"""so3jax.euler against scipy float64 in all 24 conventions, at and near gimbal lock."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import so3jax as so3

from helpers import (
    BATCH_SHAPES,
    as_jnp,
    assert_finite,
    broadcast_to_batch,
    check_transforms,
    edge_rotvecs,
    random_rotations,
    rng,
    rotation_angle_error,
)

PROPER = ["zxz", "xyx", "yzy", "zyz", "xzx", "yxy"]
TAIT_BRYAN = ["xyz", "yzx", "zxy", "xzy", "zyx", "yxz"]
SEQS = [s.upper() for s in PROPER + TAIT_BRYAN] + PROPER + TAIT_BRYAN


def is_proper(seq: str) -> bool:
    return seq[0].lower() == seq[2].lower()


def singular_middles(seq: str) -> list[float]:
    return [0.0, np.pi] if is_proper(seq) else [np.pi / 2, -np.pi / 2]


def lock_distance(seq: str, middle: np.ndarray) -> np.ndarray:
    """Distance of scipy's middle angle from its singular values."""
    if is_proper(seq):
        return np.minimum(np.abs(middle), np.abs(np.pi - middle))
    return np.pi / 2 - np.abs(middle)


def wrapped(diff: np.ndarray) -> np.ndarray:
    return np.abs((diff + np.pi) % (2 * np.pi) - np.pi)


def random_angles(seq: str, n: int, seed: int) -> np.ndarray:
    """Angles in the documented ranges, middle angle at least 0.05 from the singularity."""
    g = rng(seed)
    outer = g.uniform(-np.pi, np.pi, (n, 2))
    if is_proper(seq):
        middle = g.uniform(0.05, np.pi - 0.05, n)
    else:
        middle = g.uniform(-np.pi / 2 + 0.05, np.pi / 2 - 0.05, n)
    return np.stack([outer[:, 0], middle, outer[:, 1]], axis=-1)


def near_lock_angles(seq: str, n: int, seed: int) -> np.ndarray:
    """Middle angle at the singular values and 1e-3, 1e-6 from them (both sides)."""
    offsets = [0.0, 1e-3, -1e-3, 1e-6, -1e-6]
    middles = np.array([s + o for s in singular_middles(seq) for o in offsets])
    g = rng(seed)
    outer = g.uniform(-np.pi, np.pi, (middles.size, n, 2))
    middle = np.broadcast_to(middles[:, None], (middles.size, n))
    return np.stack([outer[..., 0], middle, outer[..., 1]], axis=-1).reshape(-1, 3)


# ---------------------------------------------------------------------------
# Against scipy
# ---------------------------------------------------------------------------


def test_to_matrix_matches_scipy(dtype, tol):
    for n, seq in enumerate(SEQS):
        angles = rng(n).uniform(-np.pi, np.pi, (200, 3)).astype(dtype)
        got = so3.euler.to_matrix(as_jnp(angles, dtype), seq)
        assert got.dtype == dtype
        want = Rotation.from_euler(seq, angles.astype(np.float64)).as_matrix()
        np.testing.assert_allclose(np.asarray(got, np.float64), want, atol=tol, rtol=0)


def test_from_matrix_matches_scipy(dtype, tol):
    R = random_rotations(300, seed=7).astype(dtype)
    R64 = R.astype(np.float64)
    for seq in SEQS:
        got = np.asarray(so3.euler.from_matrix(as_jnp(R, dtype), seq), np.float64)
        want = Rotation.from_matrix(R64).as_euler(seq)
        # The outer angles are conditioned as 1 / sin(distance to the singularity).
        dist = lock_distance(seq, want[:, 1])
        far = dist > 0.05
        err = wrapped(got - want).max(axis=-1) * np.sin(np.minimum(dist, np.pi / 2))
        assert err[far].max() <= tol, seq
        rebuilt = Rotation.from_euler(seq, got).as_matrix()
        assert rotation_angle_error(R64, rebuilt).max() <= tol, seq


def test_near_and_at_gimbal_lock_rebuild(dtype, tol):
    for n, seq in enumerate(SEQS):
        angles = near_lock_angles(seq, 20, seed=100 + n)
        R = Rotation.from_euler(seq, angles).as_matrix()
        got = so3.euler.from_matrix(as_jnp(R, dtype), seq)
        assert_finite(got, seq)
        got64 = np.asarray(got, np.float64)
        # Rebuilt by scipy (independent) and by to_matrix in the working dtype.
        assert rotation_angle_error(R, Rotation.from_euler(seq, got64).as_matrix()).max() <= tol
        own = np.asarray(so3.euler.to_matrix(got, seq), np.float64)
        assert rotation_angle_error(R, own).max() <= tol, seq


def test_ranges(dtype):
    R = random_rotations(200, seed=3).astype(dtype)
    for seq in SEQS:
        angles = np.asarray(so3.euler.from_matrix(as_jnp(R, dtype), seq), np.float64)
        assert np.all(angles[:, [0, 2]] > -np.pi) and np.all(angles[:, [0, 2]] <= np.pi)
        lo, hi = (0.0, np.pi) if is_proper(seq) else (-np.pi / 2, np.pi / 2)
        assert np.all(angles[:, 1] >= lo) and np.all(angles[:, 1] <= hi)


# ---------------------------------------------------------------------------
# Round trips
# ---------------------------------------------------------------------------


def corpus_rotations() -> np.ndarray:
    """Random rotations and the edge corpus (float64, scipy)."""
    edge = Rotation.from_rotvec(edge_rotvecs(np.float64)).as_matrix()
    return np.concatenate([random_rotations(100, seed=11), edge])


def test_matrix_round_trip(dtype, tol):
    R = corpus_rotations()
    for seq in SEQS:
        back = so3.euler.to_matrix(so3.euler.from_matrix(as_jnp(R, dtype), seq), seq)
        assert rotation_angle_error(R, back).max() <= tol, seq


def test_angle_round_trip(dtype, tol):
    for n, seq in enumerate(SEQS):
        angles = random_angles(seq, 200, seed=200 + n).astype(dtype)
        back = so3.euler.from_matrix(so3.euler.to_matrix(as_jnp(angles, dtype), seq), seq)
        err = wrapped(np.asarray(back, np.float64) - angles.astype(np.float64)).max(axis=-1)
        # The outer angles are conditioned as 1 / sin(distance to the singularity).
        dist = lock_distance(seq, angles[:, 1].astype(np.float64))
        assert (err * np.sin(dist)).max() <= tol, seq
        assert err.max() <= 20 * tol, seq  # 1 / sin(0.05)


SPECIAL = [0.0, -0.0, 1e-300, 1e-12, np.pi / 2, -np.pi / 2, np.pi, -np.pi, np.nextafter(np.pi, 0)]
special_angle = st.one_of(
    st.sampled_from(SPECIAL), st.floats(-np.pi, np.pi, allow_nan=False, width=64)
)


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(SEQS), special_angle, special_angle, special_angle)
def test_round_trip_on_special_values(seq, a0, a1, a2):
    """Outer angles at +-pi and 0, middle at and next to the singular values."""
    angles = np.array([a0, a1, a2])
    R = Rotation.from_euler(seq, angles).as_matrix()
    got = np.asarray(so3.euler.from_matrix(jnp.asarray(R), seq))
    assert np.all(np.isfinite(got))
    assert got[0] > -np.pi and got[0] <= np.pi and got[2] > -np.pi and got[2] <= np.pi
    rebuilt = Rotation.from_euler(seq, got).as_matrix()
    assert rotation_angle_error(R, rebuilt) <= 1e-13


def test_intrinsic_is_reversed_extrinsic(dtype, tol):
    angles = rng(5).uniform(-np.pi, np.pi, (50, 3)).astype(dtype)
    for seq in SEQS[:12]:
        intrinsic = so3.euler.to_matrix(as_jnp(angles, dtype), seq)
        extrinsic = so3.euler.to_matrix(as_jnp(angles[:, ::-1].copy(), dtype), seq[::-1].lower())
        np.testing.assert_allclose(intrinsic, extrinsic, atol=tol, rtol=0)


def test_composition_of_elementary_rotations(dtype, tol):
    angles = rng(6).uniform(-np.pi, np.pi, (50, 3)).astype(dtype)
    elementary = {"x": so3.rx, "y": so3.ry, "z": so3.rz}
    for seq in SEQS:
        mats = [elementary[ax](as_jnp(angles[:, i], dtype)) for i, ax in enumerate(seq.lower())]
        order = mats[::-1] if seq.islower() else mats
        want = np.asarray(order[0], np.float64) @ np.asarray(order[1]) @ np.asarray(order[2])
        got = so3.euler.to_matrix(as_jnp(angles, dtype), seq)
        np.testing.assert_allclose(np.asarray(got, np.float64), want, atol=tol, rtol=0)


# ---------------------------------------------------------------------------
# The lecture's yaw-pitch-roll example and the gimbal-lock convention
# ---------------------------------------------------------------------------


def lecture_lock_matrix(a: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The lecture's closed form of Ry(a) Rx(pi/2) Rz(c)."""
    ca, sa = np.cos(a - c), np.sin(a - c)
    zero, one = np.zeros_like(a), np.ones_like(a)
    return np.stack(
        [
            np.stack([ca, sa, zero], -1),
            np.stack([zero, zero, -one], -1),
            np.stack([-sa, ca, zero], -1),
        ],
        -2,
    )


def test_lecture_yaw_pitch_roll_example(dtype, tol):
    g = rng(8)
    a, c = g.uniform(0, 2 * np.pi, 100), g.uniform(0, 2 * np.pi, 100)
    M = lecture_lock_matrix(a, c)
    angles = np.stack([a, np.full_like(a, np.pi / 2), c], -1).astype(dtype)
    got = so3.euler.to_matrix(as_jnp(angles, dtype), "YXZ")
    np.testing.assert_allclose(np.asarray(got, np.float64), M, atol=tol, rtol=0)
    products = (
        so3.ry(as_jnp(a, dtype)) @ so3.rx(as_jnp(np.pi / 2, dtype)) @ so3.rz(as_jnp(c, dtype))
    )
    np.testing.assert_allclose(np.asarray(products, np.float64), M, atol=tol, rtol=0)

    recovered = np.asarray(so3.euler.from_matrix(as_jnp(M, dtype), "YXZ"), np.float64)
    assert np.all(wrapped(recovered[:, 0] - (a - c)) <= 4 * tol)  # only a - c is determined
    np.testing.assert_allclose(recovered[:, 1], np.pi / 2, atol=tol, rtol=0)
    np.testing.assert_array_equal(recovered[:, 2], 0.0)  # the documented choice
    assert bool(jnp.all(so3.euler.is_gimbal_locked(as_jnp(M, dtype), "YXZ")))


def test_third_angle_zero_at_exact_lock(dtype, tol):
    """Exactly locked matrices (the elementary middle factor is I or a signed permutation)."""
    g = rng(9)
    outer = g.uniform(-np.pi, np.pi, (40, 2))
    for seq in SEQS:
        for middle in singular_middles(seq):
            angles = np.stack([outer[:, 0], np.full(40, middle), outer[:, 1]], -1)
            R = Rotation.from_euler(seq, angles).as_matrix()
            R = np.where(np.abs(R) < 1e-15, 0.0, R)  # the entries that are exactly 0
            got = np.asarray(so3.euler.from_matrix(as_jnp(R, dtype), seq), np.float64)
            np.testing.assert_array_equal(got[:, 2], 0.0)
            with pytest.warns(UserWarning, match="Gimbal lock"):
                want = Rotation.from_matrix(R.astype(dtype).astype(np.float64)).as_euler(seq)
            assert wrapped(got - want).max() <= 4 * tol, seq  # scipy's convention
            rebuilt = Rotation.from_euler(seq, got).as_matrix()
            assert rotation_angle_error(R, rebuilt).max() <= tol, seq


# ---------------------------------------------------------------------------
# Gradients
# ---------------------------------------------------------------------------


def locked_matrices() -> np.ndarray:
    g = rng(10)
    a, c = g.uniform(-np.pi, np.pi, 10), g.uniform(-np.pi, np.pi, 10)
    return lecture_lock_matrix(a, c)


def assert_gradients_finite(R, seq):
    """Reverse and forward mode through from_matrix, and reverse mode through to_matrix.

    A random combination of the outputs is differentiated: one pass each, and a NaN or
    Inf anywhere in the Jacobian shows up in it.
    """
    weights = jnp.asarray(rng(20).normal(size=(R.shape[0], 3)), R.dtype)
    tangent = jnp.asarray(rng(21).normal(size=R.shape), R.dtype)

    def loss(m):
        return jnp.sum(weights * so3.euler.from_matrix(m, seq))

    assert_finite(jax.grad(loss)(R), f"reverse {seq}")
    assert_finite(jax.jvp(loss, (R,), (tangent,))[1], f"forward {seq}")
    angles = so3.euler.from_matrix(R, seq)
    assert_finite(jax.grad(lambda a: jnp.sum(so3.euler.to_matrix(a, seq)))(angles), seq)


def test_gradients_finite_on_edge_corpus_and_at_lock(dtype):
    """Edge corpus, the lecture's locked matrices, and exactly locked matrices of each seq."""
    common = np.concatenate([corpus_rotations()[::3], locked_matrices()])
    for seq in SEQS:
        angles = [[0.3, m, -1.1] for m in singular_middles(seq)]
        angles += [[2.0, m, 0.0] for m in singular_middles(seq)]
        locked = Rotation.from_euler(seq, np.array(angles)).as_matrix()
        locked = np.where(np.abs(locked) < 1e-15, 0.0, locked)  # the exact zeros
        assert_gradients_finite(as_jnp(np.concatenate([common, locked]), dtype), seq)


def test_derivative_of_round_trip_is_identity():
    """d/dt to_matrix(from_matrix(R exp(t e))) at t = 0 equals R hat(e) (closed form)."""
    R = random_rotations(50, seed=12)
    e = rng(13).normal(size=(50, 3))
    hat_e = np.swapaxes(np.cross(e[:, None, :], np.eye(3)[None]), -1, -2)  # columns e x e_i
    for seq in SEQS:

        def f(t, seq=seq):
            moved = so3.rplus(jnp.asarray(R), t[:, None] * jnp.asarray(e))
            return so3.euler.to_matrix(so3.euler.from_matrix(moved, seq), seq)

        _, tangent = jax.jvp(f, (jnp.zeros(50),), (jnp.ones(50),))
        np.testing.assert_allclose(np.asarray(tangent), R @ hat_e, atol=1e-11, rtol=0, err_msg=seq)


def test_jacobian_matches_finite_differences():
    """jvp and vjp of from_matrix along R hat(e) against central differences on SO(3)."""
    R = random_rotations(5, seed=14)
    e = rng(15).normal(size=(5, 3))
    h = 1e-6
    rotation = Rotation.from_matrix(R)
    plus = (rotation * Rotation.from_rotvec(h * e)).as_matrix()
    minus = (rotation * Rotation.from_rotvec(-h * e)).as_matrix()
    tangent = R @ np.swapaxes(np.cross(e[:, None, :], np.eye(3)[None]), -1, -2)  # R hat(e)
    cotangent = jnp.asarray(rng(16).normal(size=(5, 3)))
    for seq in ["ZYX", "zxz"]:

        def fn(m, seq=seq):
            return so3.euler.from_matrix(m, seq)

        fd = (np.asarray(fn(plus)) - np.asarray(fn(minus))) / (2 * h)
        _, fwd = jax.jvp(fn, (jnp.asarray(R),), (jnp.asarray(tangent),))
        np.testing.assert_allclose(fwd, fd, atol=1e-7, rtol=0, err_msg=seq)
        # <c, J t> from reverse mode equals the same from forward mode.
        (rev,) = jax.vjp(fn, jnp.asarray(R))[1](cotangent)
        np.testing.assert_allclose(
            np.sum(np.asarray(rev) * tangent), np.sum(cotangent * fwd), atol=1e-12, rtol=0
        )


# ---------------------------------------------------------------------------
# is_gimbal_locked
# ---------------------------------------------------------------------------


def test_is_gimbal_locked_grid(dtype):
    atol = float(np.finfo(dtype).eps) ** 0.5
    inside = np.array([0.0, 1e-9, 0.1 * atol, 0.5 * atol, 0.9 * atol])
    outside = np.array([1.5 * atol, 10 * atol, 1e-2, 0.3, 1.0])
    g = rng(16)
    offsets = np.repeat(np.concatenate([inside, outside]), 4)
    expect = np.repeat(np.arange(10) < 5, 4)
    for seq in SEQS:
        for middle in singular_middles(seq):
            toward = 1.0 if middle <= 0 else -1.0  # stay inside the range
            outer = g.uniform(-np.pi, np.pi, (offsets.size, 2))
            angles = np.stack([outer[:, 0], middle + toward * offsets, outer[:, 1]], -1)
            R = as_jnp(Rotation.from_euler(seq, angles).as_matrix(), dtype)
            got = np.asarray(so3.euler.is_gimbal_locked(R, seq))
            assert got.dtype == np.bool_
            np.testing.assert_array_equal(got, expect, err_msg=f"{seq} {middle}")
    jitted = jax.jit(so3.euler.is_gimbal_locked, static_argnames="seq")
    np.testing.assert_array_equal(np.asarray(jitted(R, seq=seq)), expect)


def test_is_gimbal_locked_atol_and_random():
    R = random_rotations(500, seed=17)
    for seq in SEQS:
        dist = lock_distance(seq, Rotation.from_matrix(R).as_euler(seq)[:, 1])
        got = np.asarray(so3.euler.is_gimbal_locked(jnp.asarray(R), seq, atol=0.2))
        clear = np.abs(dist - 0.2) > 1e-9
        np.testing.assert_array_equal(got[clear], (dist <= 0.2)[clear])


def test_is_gimbal_locked_nan_is_false():
    R = jnp.full((3, 3), jnp.nan)
    assert not bool(so3.euler.is_gimbal_locked(R, "XYZ"))


# ---------------------------------------------------------------------------
# Contract: seq, shapes, dtypes, transforms, NaN
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("bad", ["xyy", "XyZ", "abc", "xy", "xyzx", "", 3, None])
def test_bad_seq_lists_valid_ones(bad):
    for fn, arg in [
        (so3.euler.to_matrix, jnp.zeros(3)),
        (so3.euler.from_matrix, jnp.eye(3)),
        (so3.euler.is_gimbal_locked, jnp.eye(3)),
    ]:
        with pytest.raises(ValueError, match="so3jax.euler.*ZXZ.*XYZ.*zxz.*yxz"):
            fn(arg, bad)


def test_all_24_sequences_accepted():
    assert len(set(SEQS)) == 24
    for seq in SEQS:
        so3.euler.from_matrix(jnp.eye(3), seq)


@pytest.mark.parametrize(
    "fn, bad_shape, expected",
    [
        (so3.euler.to_matrix, (4,), r"\(\.\.\., 3\)"),
        (so3.euler.to_matrix, (2, 3, 1), r"\(\.\.\., 3\)"),
        (so3.euler.from_matrix, (3, 4), r"\(\.\.\., 3, 3\)"),
        (so3.euler.is_gimbal_locked, (3,), r"\(\.\.\., 3, 3\)"),
    ],
)
def test_shape_errors(fn, bad_shape, expected):
    name = fn.__name__
    with pytest.raises(ValueError, match=rf"so3jax\.euler\.{name}.*{expected}.*got shape"):
        fn(jnp.zeros(bad_shape), "XYZ")


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_batch_shapes(batch, dtype, tol):
    R = broadcast_to_batch(random_rotations(1, seed=18)[0], batch, 2)
    angles = so3.euler.from_matrix(as_jnp(R, dtype), "zyx")
    assert angles.shape == (*batch, 3) and angles.dtype == dtype
    back = so3.euler.to_matrix(angles, "zyx")
    assert back.shape == (*batch, 3, 3) and back.dtype == dtype
    assert so3.euler.is_gimbal_locked(as_jnp(R, dtype), "zyx").shape == batch
    np.testing.assert_allclose(np.asarray(back, np.float64), R, atol=tol, rtol=0)


def test_dtype_policy():
    angles = np.array([0.1, 0.2, 0.3])
    assert so3.euler.to_matrix(jnp.asarray(angles, jnp.float32), "XYZ").dtype == jnp.float32
    assert so3.euler.to_matrix(jnp.array([0, 1, 2]), "XYZ").dtype == jnp.float64
    for half in [jnp.float16, jnp.bfloat16]:
        M = so3.euler.to_matrix(jnp.asarray(angles, half), "XYZ")
        assert M.dtype == half
        back = so3.euler.from_matrix(M, "XYZ")
        assert back.dtype == half
        assert_finite(back.astype(jnp.float32))
        want = Rotation.from_euler("XYZ", angles).as_matrix()
        np.testing.assert_allclose(np.asarray(M, np.float64), want, atol=1e-2)


def test_transforms():
    R = jnp.asarray(np.concatenate([random_rotations(6, seed=19), locked_matrices()[:4]]))
    angles = so3.euler.from_matrix(R, "YXZ")
    check_transforms(lambda m: so3.euler.from_matrix(m, "YXZ"), R)
    check_transforms(lambda a: so3.euler.to_matrix(a, "zxz"), angles)
    check_transforms(lambda m: so3.euler.is_gimbal_locked(m, "xyz"), R, atol=0)


def test_nan_in_nan_out():
    R = jnp.full((2, 3, 3), jnp.nan)
    for seq in SEQS:
        assert np.all(np.isnan(np.asarray(so3.euler.from_matrix(R, seq)))), seq
    assert np.all(np.isnan(np.asarray(so3.euler.to_matrix(jnp.full(3, jnp.nan), "ZYX"))))
