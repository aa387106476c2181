"""Davenport angles and the one- and two-axis Euler sequences against scipy float64."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from so3jax._davenport import (
    from_matrix_davenport,
    is_gimbal_locked_davenport,
    to_matrix_davenport,
)
from so3jax._euler import from_matrix as euler_from_matrix
from so3jax._euler import to_matrix as euler_to_matrix

from helpers import (
    as_jnp,
    assert_finite,
    check_transforms,
    edge_rotvecs,
    random_rotations,
    rng,
    rotation_angle_error,
)

PROPER = ["zxz", "xyx", "yzy", "zyz", "xzx", "yxy"]
TAIT_BRYAN = ["xyz", "yzx", "zxy", "xzy", "zyx", "yxz"]
SEQS = [s.upper() for s in PROPER + TAIT_BRYAN] + PROPER + TAIT_BRYAN
BASIS = dict(zip("xyz", np.eye(3), strict=True))


def euler_axes(seq: str) -> tuple[np.ndarray, str]:
    """The Davenport axes and order of an Euler sequence."""
    return np.array([BASIS[c] for c in seq.lower()]), "extrinsic" if seq.islower() else "intrinsic"


def random_triple(lam: float, seed: int) -> np.ndarray:
    """Unit n1, n2 orthogonal to it, and n3 = cos(lam) n1 + sin(lam) n1 x n2 (closed form)."""
    g = rng(seed)
    n1 = g.normal(size=3)
    n1 /= np.linalg.norm(n1)
    n2 = np.cross(n1, g.normal(size=3))
    n2 /= np.linalg.norm(n2)
    n3 = np.cos(lam) * n1 + np.sin(lam) * np.cross(n1, n2)
    return np.array([n1, n2, n3])


def general_cases() -> list[tuple[np.ndarray, str]]:
    """Random orthogonal triples (lam = +-pi/2), n1 = n3, n1 = -n3, n1 != n3 at other
    angles (both signs), unnormalised rows; each in both orders."""
    lams = [np.pi / 2, -np.pi / 2, 0.0, np.pi, 0.3, -0.3, 2.5, -2.5, 1.0]
    triples = [random_triple(lam, seed=30 + k) for k, lam in enumerate(lams)]
    triples[0][0] *= 3.0  # not normalised
    triples[2][2] = triples[2][0]  # n3 = n1 exactly
    triples[3][2] = -triples[3][0]  # n3 = -n1 exactly
    return [(t, order) for t in triples for order in ("extrinsic", "intrinsic")]


ALL_CASES = [euler_axes(s) for s in SEQS] + general_cases()


def signed_lam(axes: np.ndarray, order: str) -> float:
    """lam of scipy's as_davenport for the axes (reversed for intrinsic), n3 = +-n1 as 0 / pi."""
    n = axes / np.linalg.norm(axes, axis=-1, keepdims=True)
    n1, n2, n3 = (n[0], n[1], n[2]) if order == "extrinsic" else (n[2], n[1], n[0])
    s = float(n3 @ np.cross(n1, n2))
    return float(np.arctan2(0.0 if abs(s) < 1e-14 else s, float(n1 @ n3)))


def middle_range(axes: np.ndarray, order: str) -> tuple[float, float]:
    lam = signed_lam(axes, order)
    return (-lam, np.pi - lam) if lam >= 0 else (-np.pi - lam, -lam)


def lock_distance(axes, order, middle: np.ndarray) -> np.ndarray:
    lo, hi = middle_range(axes, order)
    return np.minimum(np.abs(middle - lo), np.abs(hi - middle))


def wrapped(diff: np.ndarray) -> np.ndarray:
    return np.abs((diff + np.pi) % (2 * np.pi) - np.pi)


def scipy_angles(R64: np.ndarray, axes: np.ndarray, order: str) -> np.ndarray:
    """scipy's as_davenport, moved into our middle range where it differs (n3 = +-n1).

    For n3 = +-n1 scipy's range depends on the sign of the rounding error of
    n3.(n1 x n2); (a0 + pi, -a1, a2 + pi) is the same rotation there.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        want = Rotation.from_matrix(R64).as_davenport(axes, order)
    lo, hi = middle_range(axes, order)
    outside = (want[:, 1] < lo - 1e-9) | (want[:, 1] > hi + 1e-9)
    alternative = want * np.array([1.0, -1.0, 1.0]) + np.array([np.pi, 0.0, np.pi])
    return np.where(outside[:, None], alternative, want)


def in_range_angles(axes, order, n: int, seed: int, margin: float = 0.05) -> np.ndarray:
    lo, hi = middle_range(axes, order)
    g = rng(seed)
    outer = g.uniform(-np.pi, np.pi, (n, 2))
    middle = g.uniform(lo + margin, hi - margin, n)
    return np.stack([outer[:, 0], middle, outer[:, 1]], axis=-1)


def rebuilt(angles, axes, order) -> np.ndarray:
    return Rotation.from_davenport(axes, order, np.asarray(angles, np.float64)).as_matrix()


# ---------------------------------------------------------------------------
# Against scipy. Every eager call has N rows: the compiled primitives are shared.
# ---------------------------------------------------------------------------

N = 160


def test_to_matrix_matches_scipy(dtype, tol):
    for k, (axes, order) in enumerate(ALL_CASES):
        angles = rng(k).uniform(-4.0, 4.0, (N, 3)).astype(dtype)
        got = to_matrix_davenport(as_jnp(angles, dtype), axes, order)
        assert got.dtype == dtype
        want = rebuilt(angles, axes, order)
        np.testing.assert_allclose(np.asarray(got, np.float64), want, atol=tol, rtol=0)


def test_from_matrix_matches_scipy_and_ranges(dtype, tol):
    R = random_rotations(N, seed=7).astype(dtype)
    R64 = R.astype(np.float64)
    slack = 4 * float(np.finfo(dtype).eps)
    for axes, order in ALL_CASES:
        got = np.asarray(from_matrix_davenport(as_jnp(R, dtype), axes, order), np.float64)
        want = scipy_angles(R64, axes, order)
        # The outer angles are conditioned as 1 / sin(distance to the singularity).
        dist = lock_distance(axes, order, want[:, 1])
        err = wrapped(got - want).max(axis=-1) * np.sin(np.minimum(dist, np.pi / 2))
        assert err[dist > 0.05].max() <= tol, (axes, order)
        assert rotation_angle_error(R64, rebuilt(got, axes, order)).max() <= tol, (axes, order)
        assert np.all(got[:, [0, 2]] > -np.pi) and np.all(got[:, [0, 2]] <= np.pi)
        lo, hi = middle_range(axes, order)
        assert np.all(got[:, 1] >= lo - slack) and np.all(got[:, 1] <= hi + slack)


def test_euler_conventions_match_as_euler(dtype, tol):
    R = random_rotations(N, seed=8).astype(dtype)
    R64 = R.astype(np.float64)
    for seq in SEQS:
        got = np.asarray(from_matrix_davenport(as_jnp(R, dtype), *euler_axes(seq)), np.float64)
        want = Rotation.from_matrix(R64).as_euler(seq)
        lo, hi = (0.0, np.pi) if seq[0].lower() == seq[2].lower() else (-np.pi / 2, np.pi / 2)
        dist = np.minimum(want[:, 1] - lo, hi - want[:, 1])
        err = wrapped(got - want).max(axis=-1) * np.sin(np.minimum(dist, np.pi / 2))
        assert err[dist > 0.05].max() <= tol, seq


# ---------------------------------------------------------------------------
# Round trips, gimbal lock
# ---------------------------------------------------------------------------


def test_round_trips(dtype, tol):
    edge = Rotation.from_rotvec(edge_rotvecs(np.float64)).as_matrix()
    corpus = np.concatenate([random_rotations(N - len(edge), seed=11), edge])
    for k, (axes, order) in enumerate(ALL_CASES):
        angles = from_matrix_davenport(as_jnp(corpus, dtype), axes, order)
        back = to_matrix_davenport(angles, axes, order)
        assert rotation_angle_error(corpus, back).max() <= tol, (axes, order)
        angles = in_range_angles(axes, order, N, seed=200 + k)
        R = to_matrix_davenport(as_jnp(angles, dtype), axes, order)
        got = np.asarray(from_matrix_davenport(R, axes, order), np.float64)
        err = wrapped(got - angles.astype(dtype).astype(np.float64)).max(axis=-1)
        dist = lock_distance(axes, order, angles[:, 1])
        assert (err * np.sin(np.minimum(dist, np.pi / 2))).max() <= tol, (axes, order)


def near_lock_angles(axes, order, seed: int) -> np.ndarray:
    """N angles, the middle one at both ends of its range and 1e-3 ... 1e-12 off them."""
    offsets = [0.0, 1e-3, -1e-3, 1e-6, -1e-6, 1e-9, -1e-9, 1e-12]
    middles = np.array([s + o for s in middle_range(axes, order) for o in offsets])
    n = N // middles.size
    outer = rng(seed).uniform(-np.pi, np.pi, (middles.size, n, 2))
    middle = np.broadcast_to(middles[:, None], (middles.size, n))
    return np.stack([outer[..., 0], middle, outer[..., 1]], axis=-1).reshape(-1, 3)


def test_near_and_at_gimbal_lock(dtype, tol):
    for k, (axes, order) in enumerate(ALL_CASES):
        R = rebuilt(near_lock_angles(axes, order, seed=100 + k), axes, order)
        got = from_matrix_davenport(as_jnp(R, dtype), axes, order)
        assert_finite(got)
        got64 = np.asarray(got, np.float64)
        assert rotation_angle_error(R, rebuilt(got64, axes, order)).max() <= tol, (axes, order)
        own = np.asarray(to_matrix_davenport(got, axes, order), np.float64)
        assert rotation_angle_error(R, own).max() <= tol, (axes, order)
        # Where the lock branch was taken, scipy (locked below 1e-7) chose the same angles,
        # except where its a1 is outside our range (n3 = +-n1: its other set has a2 = pi).
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            want = Rotation.from_matrix(R.astype(dtype).astype(np.float64)).as_davenport(
                axes, order
            )
        lo, hi = middle_range(axes, order)
        inside = (want[:, 1] >= lo - 1e-9) & (want[:, 1] <= hi + 1e-9)
        locked = (got64[:, 2] == 0.0) & inside
        assert wrapped(got64[locked] - want[locked]).max(initial=0.0) <= 10 * tol, (axes, order)


def test_third_angle_zero_at_exact_lock_of_euler_axes(dtype, tol):
    outer = rng(9).uniform(-np.pi, np.pi, (N // 2, 2))
    for seq in SEQS:
        axes, order = euler_axes(seq)
        angles = np.concatenate(
            [np.stack([outer[:, 0], np.full(N // 2, m), outer[:, 1]], -1)
             for m in middle_range(axes, order)]
        )  # fmt: skip
        R = rebuilt(angles, axes, order)
        R = np.where(np.abs(R) < 1e-15, 0.0, R)  # the entries that are exactly 0
        got = np.asarray(from_matrix_davenport(as_jnp(R, dtype), axes, order), np.float64)
        np.testing.assert_array_equal(got[:, 2], 0.0)
        want = scipy_angles(R.astype(dtype).astype(np.float64), axes, order)
        assert wrapped(got - want).max() <= 4 * tol, seq
        assert rotation_angle_error(R, rebuilt(got, axes, order)).max() <= tol, seq


def test_is_gimbal_locked(dtype):
    atol = float(np.finfo(dtype).eps) ** 0.5
    offsets = np.concatenate([np.array([0.0, 0.1, 0.5, 0.9, 1.5, 10.0]) * atol, [1e-2, 0.3]])
    expect = np.repeat(np.arange(offsets.size) < 4, N // (2 * offsets.size))
    offsets = np.repeat(offsets, N // (2 * offsets.size))
    g = rng(16)
    for axes, order in [euler_axes("YXZ"), euler_axes("zxz"), *general_cases()[8:12]]:
        lo, hi = middle_range(axes, order)
        outer = g.uniform(-np.pi, np.pi, (N, 2))
        middle = np.concatenate([lo + offsets, hi - offsets])
        R = as_jnp(rebuilt(np.stack([outer[:, 0], middle, outer[:, 1]], -1), axes, order), dtype)
        got = np.asarray(is_gimbal_locked_davenport(R, axes, order))
        assert got.dtype == np.bool_
        np.testing.assert_array_equal(got, np.concatenate([expect, expect]), err_msg=order)
    R = random_rotations(N, seed=17)
    for axes, order in general_cases()[:4]:
        dist = lock_distance(axes, order, scipy_angles(R, axes, order)[:, 1])
        got = np.asarray(is_gimbal_locked_davenport(jnp.asarray(R), axes, order, atol=0.2))
        clear = np.abs(dist - 0.2) > 1e-9
        np.testing.assert_array_equal(got[clear], (dist <= 0.2)[clear])


# ---------------------------------------------------------------------------
# Derivatives
# ---------------------------------------------------------------------------


def test_jacobians_match_finite_differences():
    """jacfwd of both directions against central differences, float64, away from lock."""
    R = random_rotations(4, seed=14)
    e = rng(15).normal(size=(4, 3))
    h = 1e-6
    rotation = Rotation.from_matrix(R)
    plus = (rotation * Rotation.from_rotvec(h * e)).as_matrix()
    minus = (rotation * Rotation.from_rotvec(-h * e)).as_matrix()
    tangent = R @ np.swapaxes(np.cross(e[:, None, :], np.eye(3)[None]), -1, -2)  # R hat(e)
    step = h * np.eye(3)
    for axes, order in [general_cases()[9]]:  # the Euler axes run the same formulas

        def fm(m, axes=axes, order=order):
            return from_matrix_davenport(m, axes, order)

        def tm(a, axes=axes, order=order):
            return to_matrix_davenport(a, axes, order)

        fd = (np.asarray(fm(plus)) - np.asarray(fm(minus))) / (2 * h)
        jac = jax.vmap(jax.jacfwd(fm))(jnp.asarray(R))  # (4, 3, 3, 3)
        np.testing.assert_allclose(np.einsum("nkij,nij->nk", jac, tangent), fd, atol=1e-7)

        angles = in_range_angles(axes, order, 4, seed=18)
        fd = np.stack(
            [(rebuilt(angles + d, axes, order) - rebuilt(angles - d, axes, order)) / (2 * h)
             for d in step],
            axis=-1,
        )  # fmt: skip
        np.testing.assert_allclose(jax.vmap(jax.jacfwd(tm))(jnp.asarray(angles)), fd, atol=1e-8)


def locked_matrices(axes, order) -> np.ndarray:
    angles = [[a, m, c] for m in middle_range(axes, order) for a, c in [(0.3, -1.1), (2.0, 0.0)]]
    R = rebuilt(np.array(angles), axes, order)
    return np.where(np.abs(R) < 1e-15, 0.0, R)  # the exact zeros of the Euler axes


def assert_gradients_finite(fn, R, dtype):
    R = as_jnp(R, dtype)
    weights = jnp.asarray(rng(20).normal(size=R.shape[:-1]), dtype)
    tangent = jnp.asarray(rng(21).normal(size=R.shape), dtype)

    def loss(m):
        return jnp.sum(weights * fn(m))

    assert_finite(jax.grad(loss)(R), "reverse")
    assert_finite(jax.jvp(loss, (R,), (tangent,))[1], "forward")


def test_gradients_finite_at_lock(dtype):
    # The kernels of the Euler conventions (exact zeros skipped) and of general triples.
    cases = [euler_axes("xyz"), euler_axes("ZXZ"), general_cases()[4], general_cases()[13]]
    for axes, order in cases:
        assert_gradients_finite(
            lambda m, a=axes, o=order: from_matrix_davenport(m, a, o),
            locked_matrices(axes, order),
            dtype,
        )


# ---------------------------------------------------------------------------
# Contract: errors, dtypes, transforms, traced axes, NaN
# ---------------------------------------------------------------------------

TM, FM, GL = "to_matrix_davenport", "from_matrix_davenport", "is_gimbal_locked_davenport"
FUNCTIONS = {TM: to_matrix_davenport, FM: from_matrix_davenport, GL: is_gimbal_locked_davenport}
GOOD = np.eye(3)


@pytest.mark.parametrize(
    "name, x, axes, order, match",
    [
        (TM, np.zeros(4), GOOD, "e", r"angles of shape \(\.\.\., 3\), got shape \(4,\)"),
        (FM, np.zeros((3, 4)), GOOD, "e", r"R of shape \(\.\.\., 3, 3\), got shape \(3, 4\)"),
        (GL, np.zeros(3), GOOD, "e", r"R of shape \(\.\.\., 3, 3\), got shape \(3,\)"),
        (TM, np.zeros(3), np.eye(3)[:2], "e", r"axes of shape \(3, 3\).*got shape \(2, 3\)"),
        (FM, np.eye(3), np.zeros(3), "e", r"axes of shape \(3, 3\).*got shape \(3,\)"),
        (FM, np.eye(3), np.zeros((2, 3, 3)), "e", r"axes of shape \(3, 3\)"),
        (TM, np.zeros(3), [[1, 0, 0], [1, 1, 0], [0, 0, 1]], "e", r"axes\[1\] must be orth"),
        (FM, np.eye(3), [[1, 0, 0], [0, 1, 0], [0, 1, 1]], "i", r"axes\[1\] must be orth"),
        (GL, np.eye(3), [[1, 0, 0], [0, 1, 1e-6], [0, 0, 1]], "e", r"axes\[1\] must be orth"),
        (FM, np.eye(3), [[1, 0, 0], [0, 0, 0], [0, 0, 1]], "e", r"axes\[1\] is zero"),
        (TM, np.zeros(3), [[0, 0, 0], [0, 1, 0], [0, 0, 1]], "e", r"axes\[0\] is zero"),
        (FM, np.eye(3), GOOD, "extrinsinc", r"order must be 'extrinsic' or 'intrinsic'"),
        (GL, np.eye(3), GOOD, "X", r"order must be"),
    ],
)
def test_errors(name, x, axes, order, match):
    with pytest.raises(ValueError, match=rf"so3jax\.euler\.{name}: .*{match}"):
        FUNCTIONS[name](jnp.asarray(x), axes, order)


def test_orthogonality_tolerance():
    # Within scipy's 1e-7, and float32 / bfloat16 roundings of orthogonal axes, pass.
    R = jnp.asarray(random_rotations(N, seed=4))
    from_matrix_davenport(R, [[1, 0, 0], [0, 1, 5e-8], [0, 0, 1]])
    axes = random_triple(0.7, seed=1)
    for dtype in (jnp.float32, jnp.bfloat16):
        from_matrix_davenport(R, jnp.asarray(axes, dtype))


def test_dtypes():
    angles = np.tile([0.1, 0.2, 0.3], (N, 1))
    axes = random_triple(1.0, seed=2)
    want = rebuilt(angles, axes, "extrinsic")
    for dtype in [jnp.float16, jnp.bfloat16]:
        R = to_matrix_davenport(jnp.asarray(angles, dtype), axes)
        assert R.dtype == dtype
        back = from_matrix_davenport(R, axes)
        assert back.dtype == dtype
        assert is_gimbal_locked_davenport(R, axes).dtype == jnp.bool_
        np.testing.assert_allclose(np.asarray(R, np.float64), want, atol=2e-2)
        np.testing.assert_allclose(np.asarray(back, np.float64), angles, atol=5e-2)
    ints = np.tile([0, 1, 2], (N, 1))
    R = to_matrix_davenport(jnp.asarray(ints), axes)  # ints: the default float
    assert R.dtype == jnp.float64
    np.testing.assert_allclose(R, rebuilt(ints, axes, "extrinsic"), atol=1e-13)


def test_transforms_and_traced_axes():
    R = jnp.asarray(random_rotations(N, seed=19))
    axes, order = general_cases()[9]
    angles = from_matrix_davenport(R, axes, order)
    check_transforms(lambda m: from_matrix_davenport(m, axes, order), R)
    check_transforms(lambda x: to_matrix_davenport(x, axes, order), angles)
    check_transforms(lambda m: is_gimbal_locked_davenport(m, axes, order), R, atol=0)
    # Axes as a traced argument give the values of concrete axes.
    traced = jax.jit(from_matrix_davenport, static_argnames="order")
    np.testing.assert_allclose(traced(R, jnp.asarray(axes), order=order), angles, atol=1e-12)
    # vmap over the axes, one triple per rotation.
    cases = ALL_CASES[12:24] + general_cases()[::2]  # the extrinsic ones
    stacked = jnp.asarray(np.stack([a for a, _ in cases]))
    got = jax.vmap(from_matrix_davenport)(R[: len(cases)], stacked)
    back = jax.vmap(to_matrix_davenport)(got, stacked)
    for k, (a, _) in enumerate(cases):
        np.testing.assert_allclose(got[k], from_matrix_davenport(R[k], a), atol=1e-12)
    np.testing.assert_allclose(back, R[: len(cases)], atol=1e-13)


def test_batch_shapes():
    axes = random_triple(0.4, seed=3)
    for batch in [(), (3, 1, 2, 1)]:
        R = np.broadcast_to(random_rotations(1, seed=18)[0], (*batch, 3, 3))
        angles = from_matrix_davenport(jnp.asarray(R), axes)
        assert angles.shape == (*batch, 3)
        back = to_matrix_davenport(angles, axes)
        assert back.shape == (*batch, 3, 3)
        assert is_gimbal_locked_davenport(jnp.asarray(R), axes).shape == batch
        np.testing.assert_allclose(np.asarray(back), R, atol=1e-13, rtol=0)


def test_nan_in_nan_out():
    for axes, order in [euler_axes("xyz"), euler_axes("ZXZ"), general_cases()[8]]:
        got = from_matrix_davenport(jnp.full((N, 3, 3), jnp.nan), axes, order)
        assert np.all(np.isnan(np.asarray(got)))
        got = to_matrix_davenport(jnp.full((N, 3), jnp.nan), axes, order)
        assert np.all(np.isnan(np.asarray(got)))
    got = from_matrix_davenport(jnp.asarray(random_rotations(N)), np.full((3, 3), np.nan))
    assert np.all(np.isnan(np.asarray(got)))


# ---------------------------------------------------------------------------
# One- and two-axis Euler sequences in to_matrix
# ---------------------------------------------------------------------------

SHORT = [*"xyzXYZ"] + [a + b for c in ("xyz", "XYZ") for a in c for b in c if a != b]


def test_short_sequences_match_scipy(dtype, tol):
    for k, seq in enumerate(SHORT):
        angles = rng(k).uniform(-4.0, 4.0, (N, len(seq))).astype(dtype)
        got = euler_to_matrix(as_jnp(angles, dtype), seq)
        assert got.dtype == dtype and got.shape == (N, 3, 3)
        want = Rotation.from_euler(seq, angles.astype(np.float64)).as_matrix()
        np.testing.assert_allclose(np.asarray(got, np.float64), want, atol=tol, rtol=0)
    if dtype == np.float64:  # jit may fuse float32 differently
        check_transforms(lambda a: euler_to_matrix(a, "zy"), jnp.asarray(angles[:, :2]))


@pytest.mark.parametrize(
    "seq, shape, match",
    [
        ("xy", (3,), r"to_matrix: expected angles of shape \(\.\.\., 2\) for seq 'xy'"),
        ("Z", (), r"to_matrix: expected angles of shape \(\.\.\., 1\) for seq 'Z'"),
        ("z", (4, 2), r"to_matrix: expected angles of shape \(\.\.\., 1\).*got shape \(4, 2\)"),
        ("xx", (2,), r"to_matrix: seq must be a string of 1 to 3 letters"),
        ("xY", (2,), r"to_matrix: seq must be a string of 1 to 3 letters"),
    ],
)
def test_short_sequence_errors(seq, shape, match):
    with pytest.raises(ValueError, match=rf"so3jax\.euler\.{match}"):
        euler_to_matrix(jnp.zeros(shape), seq)


def test_from_matrix_says_three_letters():
    for seq in ["x", "ZY"]:
        expected = r"from_matrix: seq must be a string of three letters.*to_matrix"
        with pytest.raises(ValueError, match=expected):
            euler_from_matrix(jnp.eye(3), seq)
