"""keyframe_slerp and rotation_spline against scipy's Slerp and RotationSpline (float64).

scipy's ``RotationSpline`` stops its fixed-point iteration for the keyframe rates at a
relative change of 1e-9 (or after 10 steps), which leaves errors up to 1e-9 and more
in its rates and accelerations; so3jax solves the same conditions to rounding. The
oracle is therefore scipy's own class with its documented iteration limits raised
(``MAX_ITER``, ``TOL``), which converges on every case used here; stock scipy is
compared on gentle data, where its iteration converges too.
"""

from __future__ import annotations

import contextlib
import functools
import math
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, RotationSpline, Slerp, _rotation_spline

import so3jax as so3
from so3jax._interp import keyframe_slerp, rotation_spline

from helpers import conjugated_pi_rotations, random_rotations, rng


class ConvergedSpline(RotationSpline):
    """scipy's RotationSpline with its fixed-point iteration run to convergence."""

    MAX_ITER = 3000
    TOL = 1e-15


def _series(coeff, x: np.ndarray, n_terms: int = 14) -> np.ndarray:
    return np.asarray(sum(coeff(n) * x**j for j, n in enumerate(range(2, 2 + n_terms))))


def _accurate_nonlinear_term(rotvecs, rotvecs_dot):
    """scipy's ``_angular_acceleration_nonlinear_term`` with its three coefficients
    evaluated without cancellation (Taylor series below t = 1; scipy's closed forms lose
    up to half their digits for t near 1e-3, about 1e-12 in the acceleration)."""
    t = np.linalg.norm(rotvecs, axis=1)
    x = t**2
    small = t < 1
    ts = np.where(small, 1.0, t)
    f = math.factorial
    k1 = np.where(
        small,
        _series(lambda n: (-1) ** n * (2 * n - 2) / f(2 * n), x),
        (-ts * np.sin(ts) - 2 * (np.cos(ts) - 1)) / ts**4,
    )
    k2 = np.where(
        small,
        _series(lambda n: (-1) ** n * (2 - 2 * n) / f(2 * n + 1), x),
        (-2 * ts + 3 * np.sin(ts) - ts * np.cos(ts)) / ts**5,
    )
    k3 = np.where(small, _series(lambda n: (-1) ** n / f(2 * n - 1), x), (ts - np.sin(ts)) / ts**3)
    dp = np.sum(rotvecs * rotvecs_dot, axis=1)[:, None]
    cp = np.cross(rotvecs, rotvecs_dot)
    return dp * (k1[:, None] * cp + k2[:, None] * np.cross(rotvecs, cp)) + k3[:, None] * np.cross(
        rotvecs_dot, cp
    )


def _sequences(k: int, dtype) -> tuple[np.ndarray, np.ndarray]:
    """Keyframe sequences of length k, (S, k) times and (S, k, 3, 3) rotations, float64
    values exactly representable in dtype: a random walk, near-180-degree steps, tiny and
    zero steps, very uneven times, and Haar-random keyframes."""
    g = rng(k)
    steps = []
    times = []
    near_pi = np.pi - (1e-6 if dtype == np.float64 else 1e-3)
    for kind in range(5):
        n = k - 1
        if kind == 0:
            w = g.normal(scale=0.6, size=(n, 3))
            dt = g.uniform(0.2, 2.0, n)
        elif kind == 1:
            axes = g.normal(size=(n, 3))
            w = near_pi * axes / np.linalg.norm(axes, axis=-1, keepdims=True)
            w[::2] *= 0.3  # mixed with ordinary steps
            dt = g.uniform(0.5, 1.5, n)
        elif kind == 2:
            scales = np.array([0.0, 1e-9, 1e-6, 1e-3, 0.3])[np.arange(n) % 5]
            w = scales[:, None] * g.normal(size=(n, 3))
            dt = g.uniform(0.5, 1.5, n)
        elif kind == 3:
            w = g.normal(scale=0.4, size=(n, 3))
            dt = np.where(np.arange(n) % 2 == 0, 0.02, 3.0)
        else:
            w = Rotation.from_matrix(random_rotations(n, seed=k)).as_rotvec()
            dt = g.uniform(0.5, 1.5, n)
        steps.append(w)
        times.append(np.concatenate([[g.uniform(-1, 1)], dt]).cumsum())
    R = []
    for w in steps:
        chain = [random_rotations(1, seed=len(R))[0]]
        for wi in w:
            chain.append(chain[-1] @ Rotation.from_rotvec(wi).as_matrix())
        R.append(np.stack(chain))
    T = np.array(times).astype(dtype).astype(np.float64)
    return T, np.array(R).astype(dtype).astype(np.float64)


def _queries(T: np.ndarray, inside: bool, n_random: int = 12) -> np.ndarray:
    """Per sequence: the keyframes, the midpoints, random times, and unless inside, times
    up to half an end interval before and after the keyframes (scipy extrapolates)."""
    g = rng(7)
    mids = 0.5 * (T[:, 1:] + T[:, :-1])
    lo, hi = T[:, :1], T[:, -1:]
    rand = lo + (hi - lo) * g.uniform(size=(T.shape[0], n_random))
    q = [T, mids, rand]
    if not inside:
        u = g.uniform(0.01, 0.5, size=(T.shape[0], 2))
        q += [lo - u[:, :1] * (T[:, 1:2] - lo), hi + u[:, 1:] * (hi - T[:, -2:-1])]
    return np.concatenate(q, axis=1)


def _scipy_spline(T, R, q, cls: type[RotationSpline] = ConvergedSpline):
    out = [], [], []
    patch = mock.patch.object(
        _rotation_spline, "_angular_acceleration_nonlinear_term", _accurate_nonlinear_term
    )
    with patch if cls is ConvergedSpline else contextlib.nullcontext():
        return _scipy_spline_runs(T, R, q, cls, out)


def _scipy_spline_runs(T, R, q, cls, out):
    for Ti, Ri, qi in zip(T, R, q, strict=True):
        s = cls(Ti, Rotation.from_matrix(Ri))
        out[0].append(s(qi).as_matrix())
        out[1].append(s(qi, 1))
        out[2].append(s(qi, 2))
    return tuple(np.array(x) for x in out)


SPLINE = jax.jit(jax.vmap(rotation_spline))
SLERP = jax.jit(jax.vmap(keyframe_slerp))
SLERP1 = jax.jit(keyframe_slerp)
# Float32 bounds, relative to the size of the rotation entries, rates and accelerations
# of each sequence; float64: 1e-12 throughout.
TOL32 = {"R": 2e-5, "rate": 1e-4, "accel": 1e-3}
NAMES = ["R", "rate", "accel"]


def _rel_err(x, ref, scale=None) -> np.ndarray:
    """Per sequence max |x - ref| / (1 + max |ref|), or over ``scale`` if given."""
    axes = tuple(range(1, ref.ndim))
    x = np.asarray(x, np.float64)
    if scale is None:
        scale = 1 + np.abs(ref).max(axis=axes)
    return np.abs(x - ref).max(axis=axes) / scale


def _scales(ref) -> list[np.ndarray]:
    """Error scales per sequence: 1 for the matrices, 1 + |w| for the rates and
    1 + |w|^2 + |dw/dt| for the accelerations (the size of each of their terms)."""
    w = np.abs(ref[1]).max(axis=(1, 2))
    return [np.ones_like(w), 1 + w, 1 + w**2 + np.abs(ref[2]).max(axis=(1, 2))]


@functools.cache
def _spline_case(k: int, dtype: np.dtype):
    """One compiled call per (k, dtype) that every spline test below shares: keyframes,
    the ulp before each keyframe, midpoints, random times, times beyond both ends."""
    T, R = _sequences(k, dtype)
    q = _queries(T, inside=False)
    before = np.nextafter(T.astype(dtype), -np.inf).astype(np.float64)
    q = np.concatenate([q, before], axis=1).astype(dtype).astype(np.float64)
    got = SPLINE(jnp.asarray(T, dtype), jnp.asarray(R, dtype), jnp.asarray(q, dtype))
    return T, R, q, got


@pytest.mark.parametrize("k", [2, 3, 6])
def test_spline_matches_scipy(k, dtype):
    T, R, q, got = _spline_case(k, np.dtype(dtype))
    ref = _scipy_spline(T, R, q)
    for name, x, r, scale in zip(NAMES, got, ref, _scales(ref), strict=True):
        assert x.dtype == dtype
        err = _rel_err(x, r, scale)
        bound = 1e-12 if dtype == np.float64 else TOL32[name]
        assert np.all(err <= bound), f"{name}: {err}"


@pytest.mark.parametrize("k", [3, 6])
def test_spline_continuity_at_keyframes(k, dtype):
    # At each interior keyframe (the interval starting there) against the ulp before it
    # (the interval ending there): value, rate and acceleration agree.
    T, R, q, got = _spline_case(k, np.dtype(dtype))
    at = slice(1, k - 1)
    before = slice(q.shape[1] - k + 1, q.shape[1] - 1)
    for name, x in zip(NAMES, got, strict=True):
        x = np.asarray(x, np.float64)
        scale = 1.0 + np.abs(x).max(axis=tuple(range(1, x.ndim)))
        jump = np.abs(x[:, at] - x[:, before]).max(axis=tuple(range(1, x.ndim)))
        bound = 1e-11 if dtype == np.float64 else 2e-3
        assert np.all(jump <= bound * scale), (name, jump / scale)
    # At a keyframe the value is the keyframe.
    np.testing.assert_allclose(got[0][:, :k], R, atol=64 * float(jnp.finfo(dtype).eps), rtol=0)


def test_spline_vs_stock_scipy_on_gentle_data():
    # Small steps: scipy's own stopping rule has converged there to about 1e-11.
    g = rng(3)
    T = np.cumsum(g.uniform(0.5, 1.5, (5, 6)), axis=1)
    R = Rotation.from_rotvec(np.cumsum(g.normal(scale=0.1, size=(5, 6, 3)), axis=1).reshape(-1, 3))
    R = R.as_matrix().reshape(5, 6, 3, 3)
    _, _, q, _ = _spline_case(6, np.dtype(np.float64))
    q = T[:, :1] + (T[:, -1:] - T[:, :1]) * np.linspace(0, 1, q.shape[1])
    got = SPLINE(T, R, q)
    ref = _scipy_spline(T, R, q, cls=RotationSpline)
    for x, r, bound in zip(got, ref, [1e-12, 1e-10, 1e-9], strict=True):
        np.testing.assert_allclose(x, r, atol=bound, rtol=0)


def test_nan_and_traced_order():
    # Same shapes as _spline_case(6, float64), so the same compiled call.
    T, R, q, _ = _spline_case(6, np.dtype(np.float64))
    T, R, q = T.copy(), R.copy(), q.copy()
    q[0, 3] = np.nan
    R[1, 2, 0, 0] = np.nan  # a NaN keyframe: the whole spline
    T[2, 4] = T[2, 3]  # traced times out of order: NaN
    got = SPLINE(T, R, q)
    for x in got:
        x = np.asarray(x).reshape(*x.shape[:2], -1)
        assert np.all(np.isnan(x[0, 3])) and np.all(np.isfinite(np.delete(x[0], 3, axis=0)))
        assert np.all(np.isnan(x[1])) and np.all(np.isnan(x[2])) and np.all(np.isfinite(x[3:]))


@pytest.mark.parametrize("k", [2, 8])
def test_slerp_matches_scipy(k, dtype):
    T, R = _sequences(k, dtype)
    q = _queries(T, inside=True).astype(dtype).astype(np.float64)
    ref = []
    for Ti, Ri, qi in zip(T, R, q, strict=True):
        ref.append(Slerp(Ti, Rotation.from_matrix(Ri))(qi).as_matrix())
    got = SLERP(jnp.asarray(T, dtype), jnp.asarray(R, dtype), jnp.asarray(q, dtype))
    assert got.dtype == dtype
    err = _rel_err(got, np.array(ref))
    assert np.all(err <= (1e-13 if dtype == np.float64 else 2e-5)), err


def test_slerp_exact_half_turns():
    # A step of exactly pi has two shortest arcs; the result must be on one of scipy's.
    P = conjugated_pi_rotations(6)
    R0 = random_rotations(6)
    keys = np.stack([R0, R0 @ P], axis=1)
    a = np.array([0.0, 0.25, 0.5, 1.0])
    got = np.asarray(SLERP(np.tile([0.0, 1.0], (6, 1)), keys, np.tile(a, (6, 1))))
    for i in range(6):
        r = Rotation.from_matrix(P[i]).as_rotvec()
        arcs = [R0[i] @ Rotation.from_rotvec(sign * a[:, None] * r).as_matrix() for sign in (1, -1)]
        assert min(np.abs(arc - got[i]).max() for arc in arcs) < 1e-12, i


def test_slerp_out_of_range_and_nan():
    T = np.array([0.0, 1.0, 2.5])
    R = random_rotations(3)
    out = SLERP1(T, R, np.array([-1e-9, 2.5 + 1e-9, np.nan, 1.0, 0.0, 2.5]))
    assert np.all(np.isnan(out[:3])) and np.all(np.isfinite(out[3:]))
    R_nan = R.copy()
    R_nan[2, 0, 0] = np.nan
    out = SLERP1(T, R_nan, np.array([0.5, 2.0, 0.0, 1.0, 2.5, 1.5]))
    out = np.asarray(out)
    assert np.all(np.isfinite(out[[0, 2, 3]])) and np.all(np.isnan(out[[1, 4, 5]]))
    # Traced times in the wrong order: NaN, not an exception.
    out = SLERP1(np.array([0.0, 2.0, 1.0]), R, np.array([0.5, 2.0, 0.0, 1.0, 2.5, 1.5]))
    assert np.all(np.isnan(out))


BAD_SHAPES = [
    ("times", np.zeros((3, 1)), np.zeros((3, 3, 3)), r"expected times of shape \(k,\) with k >= 2"),
    ("times", np.zeros((1,)), np.zeros((1, 3, 3)), r"expected times of shape \(k,\) with k >= 2"),
    ("rotations", np.arange(3.0), np.zeros((4, 3, 3)), r"expected rotations of shape \(k, 3, 3\)"),
    ("rotations", np.arange(3.0), np.zeros((3, 3, 4)), r"expected rotations of shape \(k, 3, 3\)"),
    (
        "times",
        np.array([0.0, 1.0, 1.0]),
        np.zeros((3, 3, 3)),
        r"expected times in strictly increasing",
    ),
]


@pytest.mark.parametrize("fn", [keyframe_slerp, rotation_spline])
@pytest.mark.parametrize(("arg", "times", "rotations", "message"), BAD_SHAPES)
def test_bad_input_raises(fn, arg, times, rotations, message):
    with pytest.raises(ValueError, match=rf"so3jax\.{fn.__name__}: {message}") as info:
        fn(times, rotations, 0.5)
    assert arg in str(info.value)
    if arg == "rotations":
        assert str(np.zeros(rotations.shape).shape) in str(info.value)


def test_dtypes():
    # The dtype policy is shared by both functions (float32 spline: test_spline_matches_scipy).
    R = random_rotations(3)
    q32 = jnp.array([0.5, 2.0], jnp.float32)
    out = SLERP1(np.array([0, 1, 3]), jnp.asarray(R, jnp.float32), q32)
    assert out.dtype == jnp.float32
    out = SLERP1(np.array([0, 1, 3]), jnp.asarray(R, jnp.bfloat16), q32.astype(jnp.bfloat16))
    assert out.dtype == jnp.bfloat16
    np.testing.assert_allclose(
        out.astype(np.float32),
        Slerp([0, 1, 3], Rotation.from_matrix(R))([0.5, 2.0]).as_matrix(),
        atol=0.02,
    )


def test_eager_jit_vmap():
    # Eager calls on each sequence against the jitted, vmapped calls above.
    T, R, q, got = _spline_case(6, np.dtype(np.float64))
    for x, y in zip(rotation_spline(T[4], R[4], q[4]), got, strict=True):
        np.testing.assert_allclose(x, y[4], atol=1e-13, rtol=0)
    T, R = _sequences(8, np.float64)
    q = _queries(T, inside=True)
    got = SLERP(T, R, q)
    for i in (0, 4):
        np.testing.assert_allclose(keyframe_slerp(T[i], R[i], q[i]), got[i], atol=1e-13, rtol=0)
        np.testing.assert_allclose(SLERP1(T[i], R[i], q[i]), got[i], atol=1e-13, rtol=0)


def _central_jacobian(f, x: np.ndarray, h: float) -> np.ndarray:
    cols = []
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = h
        e = e.reshape(x.shape)
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
    return np.stack(cols, axis=-1)


def test_slerp_derivatives_match_central_differences():
    # Tangent perturbations R_i exp(d_i) of the keyframes, and the query times.
    T = np.array([0.0, 0.6, 1.5, 2.2])
    R = random_rotations(4, seed=9)
    q = np.array([0.2, 0.6, 1.9, 2.2])

    def f(d, t):
        return keyframe_slerp(T, jnp.einsum("kij,kjl->kil", R, so3.exp(d)), t).reshape(-1)

    d0 = np.zeros((4, 3))
    J_d, J_t = jax.jit(jax.jacfwd(f, argnums=(0, 1)))(d0, q)
    c = rng(2).normal(size=J_d.shape[0])
    g = jax.jit(jax.grad(lambda d: jnp.dot(f(d, q), c)))(d0)
    np.testing.assert_allclose(g, np.einsum("i,i...->...", c, J_d), atol=1e-10, rtol=0)
    f_jit = jax.jit(f)
    fd_d = _central_jacobian(lambda d: f_jit(d, q), d0, 1e-6)
    np.testing.assert_allclose(np.asarray(J_d).reshape(fd_d.shape), fd_d, atol=1e-6, rtol=1e-6)
    fd_t = _central_jacobian(lambda t: f_jit(d0, t), q, 1e-6)
    for j in (0, 2):  # away from keyframes (one-sided at them)
        np.testing.assert_allclose(np.asarray(J_t)[:, j], fd_t[:, j], atol=1e-6, rtol=1e-6)


def test_spline_derivatives_match_central_differences():
    # Sequence 0 of the float64 case (k = 6): tangent perturbations R_i exp(d_i) of its
    # keyframes and the query times, against central differences computed with the
    # compiled call the other tests share.
    T, R, q, _ = _spline_case(6, np.dtype(np.float64))
    S, k = T.shape
    inner = slice(k, 2 * k - 1 + 12)  # the midpoints and random times: no keyframe near

    def f(d, t):
        Rt, w, a = rotation_spline(T[0], jnp.einsum("kij,kjl->kil", R[0], so3.exp(d)), t)
        return jnp.concatenate([Rt.reshape(-1, 9), w, a], axis=-1)

    d0 = np.zeros((k, 3))
    c = rng(2).normal(size=(q.shape[1], 15))

    @jax.jit
    def derivatives(d, t):
        J_d = jax.jacfwd(f)(d, t)
        _, J_t = jax.jvp(lambda t_: f(d, t_), (t,), (jnp.ones_like(t),))
        g = jax.grad(lambda d_: jnp.sum(f(d_, t) * c))(d)
        return J_d, J_t, g

    J_d, J_t, g = derivatives(d0, q[0])
    np.testing.assert_allclose(g, np.einsum("qo,qo...->...", c, J_d), atol=1e-10, rtol=0)
    h = 1e-6
    # Central differences in batches of S sequences (all copies of sequence 0).
    rows = []
    for sign in (1.0, -1.0):
        for i in range(k * 3):
            e = np.zeros(k * 3)
            e[i] = sign * h
            rows.append(
                np.einsum("kij,kjl->kil", R[0], Rotation.from_rotvec(e.reshape(k, 3)).as_matrix())
            )
    rows += [R[0]] * ((-len(rows)) % S)
    Rb = np.array(rows).reshape(-1, S, k, 3, 3)
    qb = np.broadcast_to(q[0], (S, q.shape[1]))
    Tb = np.broadcast_to(T[0], (S, k))
    vals = []
    for x in Rb:
        Rt, w, a = SPLINE(Tb, x, qb)
        vals.append(np.concatenate([np.asarray(Rt).reshape(S, -1, 9), w, a], axis=-1))
    vals = np.concatenate(vals)[: 2 * k * 3]
    fd_d = (vals[: k * 3] - vals[k * 3 :]) / (2 * h)  # (18, Q, 15)
    fd_d = np.moveaxis(fd_d, 0, -1).reshape(J_d.shape)
    scale = 1 + np.abs(J_d).max()
    np.testing.assert_allclose(J_d[inner] / scale, fd_d[inner] / scale, atol=1e-7, rtol=0)
    plus = SPLINE(Tb, R[:1].repeat(S, 0), qb + h)
    minus = SPLINE(Tb, R[:1].repeat(S, 0), qb - h)
    fd_t = [
        (np.asarray(p)[0] - np.asarray(m_)[0]) / (2 * h) for p, m_ in zip(plus, minus, strict=True)
    ]
    fd_t = np.concatenate([fd_t[0].reshape(-1, 9), fd_t[1], fd_t[2]], axis=-1)
    scale = 1 + np.abs(J_t).max()
    np.testing.assert_allclose(J_t[inner] / scale, fd_t[inner] / scale, atol=1e-7, rtol=0)
