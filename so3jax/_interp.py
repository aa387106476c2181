r"""Interpolation of rotations given at keyframe times: piecewise slerp and a C2 spline.

``keyframe_slerp`` is scipy's ``Slerp``: the geodesic R_i exp(a log(R_i^T R_{i+1})) on
each interval. ``rotation_spline`` is scipy's ``RotationSpline``: on interval i the
rotation is R_i exp(r_i(t - t_i)) with a cubic rotation vector r_i, and the angular rates
at the interior keyframes are chosen so that rate and acceleration are continuous.
Those continuity conditions are nonlinear in the rates; scipy solves them by a
fixed-point iteration that stops at a relative change of 1e-9 (or after 10 steps), here
they are solved by Newton's method to rounding, so both agree where scipy's iteration
has converged. Keyframe arguments are one sequence, times (k,) and rotations (k, 3, 3);
use ``jax.vmap`` for several sequences.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from ._coeffs import sin_remainder_over_cube, versine_over_sq
from ._numerics import eps, prepare
from ._skew import cross, hat_raw
from ._so3 import (
    exp_raw,
    log_raw,
    matmul_raw,
    matvec_raw,
    right_jacobian_inverse_raw,
    right_jacobian_raw,
    transpose,
)
from ._typing import Float, Real

# Newton steps before giving up (it converges quadratically in a handful of steps).
_MAX_NEWTON = 30

# ---------------------------------------------------------------------------
# Keyframe checks
# ---------------------------------------------------------------------------


def _prepare_keyframes(
    fn: str, times: ArrayLike, rotations: ArrayLike, t: ArrayLike
) -> tuple[Array, Array, Array, Array, np.dtype]:
    """Check the shapes, cast to one compute dtype, and check concrete times for order.

    Returns the cast times, rotations, query times, whether the times are increasing
    (a traced boolean) and the output dtype.
    """
    times_a, rot_a = jnp.asarray(times), jnp.asarray(rotations)
    if times_a.ndim != 1 or times_a.shape[0] < 2:
        raise ValueError(
            f"so3jax.{fn}: expected times of shape (k,) with k >= 2, "
            f"got shape {tuple(times_a.shape)}"
        )
    k = times_a.shape[0]
    if tuple(rot_a.shape) != (k, 3, 3):
        raise ValueError(
            f"so3jax.{fn}: expected rotations of shape (k, 3, 3) with k = {k} "
            f"(the length of times), got shape {tuple(rot_a.shape)}"
        )
    (times_a, rot_a, t_a), dtype = prepare(
        fn, ("times", times_a, (k,)), ("rotations", rot_a, (k, 3, 3)), ("t", t, ())
    )
    dt = times_a[1:] - times_a[:-1]
    try:
        concrete = np.asarray(dt)
    except jax.errors.TracerArrayConversionError:
        concrete = None
    if concrete is not None and np.any(concrete <= 0):  # NaN passes: NaN out
        raise ValueError(
            f"so3jax.{fn}: expected times in strictly increasing order, got {np.asarray(times)}"
        )
    return times_a, rot_a, t_a, ~jnp.any(dt <= 0), dtype


def _segments(times: Array, rotations: Array, increasing: Array) -> tuple[Array, Array]:
    """Interval lengths (1 where the times are not increasing) and log(R_i^T R_{i+1})."""
    dt = jnp.where(increasing, times[1:] - times[:-1], 1.0)
    r = log_raw(matmul_raw(transpose(rotations[:-1]), rotations[1:]))
    return dt, r


# ---------------------------------------------------------------------------
# Keyframe slerp
# ---------------------------------------------------------------------------


def keyframe_slerp(
    times: Real[ArrayLike, " k"],
    rotations: Real[ArrayLike, "k 3 3"],
    t: Real[ArrayLike, "*batch"],
) -> Float[Array, "*batch 3 3"]:
    r"""Piecewise geodesic interpolation between keyframes (scipy's ``Slerp``).

    For t_i <= t <= t_{i+1}: R_i exp(a log(R_i^T R_{i+1})), a = (t - t_i) / (t_{i+1} - t_i):
    constant angular rate about a fixed axis on each interval, along the shorter arc.
    As in scipy, a query equal to an interior keyframe time uses the interval that ends
    there (the result is that keyframe's rotation up to rounding); for a 180-degree step
    the arc is that of ``log``'s rotation vector. Query times outside [t_0, t_{k-1}]
    give NaN (scipy raises; traced values cannot), and so do all queries when traced
    times are not strictly increasing (concrete times are checked: ``ValueError``).
    Differentiable in the rotations, the times and the query times (one-sided at a
    keyframe).

    Args:
        times: keyframe times, shape (k,), k >= 2, strictly increasing.
        rotations: keyframe rotation matrices, shape (k, 3, 3).
        t: query times, any shape (...).

    Returns:
        Rotation matrices, shape (..., 3, 3).

    Examples:
        >>> times = jnp.array([0.0, 1.0, 3.0])
        >>> rotations = so3.rz(jnp.array([0.0, 1.0, 0.0]))
        >>> R = so3.keyframe_slerp(times, rotations, jnp.array([0.5, 2.0]))
        >>> print(so3.log(R).round(4))
        [[0.  0.  0.5]
         [0.  0.  0.5]]
    """
    times, rotations, t, increasing, dtype = _prepare_keyframes(
        "keyframe_slerp", times, rotations, t
    )
    dt, r = _segments(times, rotations, increasing)
    k = times.shape[0]
    # side="left": the interval (t_{i-1}, t_i] ends at t_i; t_0 joins the first one.
    idx = jnp.searchsorted(times, t, side="left") - 1
    idx = jnp.where(t == times[0], 0, idx)
    valid = (idx >= 0) & (idx <= k - 2) & increasing
    i = jnp.clip(idx, 0, k - 2)
    # Double where: out-of-range queries take a = 0 so that no gradient turns NaN.
    alpha = jnp.where(valid, (t - times[i]) / dt[i], 0.0)
    R = matmul_raw(rotations[i], exp_raw(alpha[..., None] * r[i]))
    return jnp.where(valid[..., None, None], R, jnp.nan).astype(dtype)


# ---------------------------------------------------------------------------
# The C2 spline: continuity conditions and their Newton solve
# ---------------------------------------------------------------------------


class _System(NamedTuple):
    dt: Array  # (n - 1,) interval lengths
    r: Array  # (n - 1, 3) rotation vector of each interval
    jr: Array  # (n - 1, 3, 3) J_r(r): derivative of r -> angular rate
    ji: Array  # (n - 1, 3, 3) J_r(r)^-1: angular rate -> derivative of r
    first: Array  # (3,) fixed rate at the first keyframe, r_0 / dt_0
    last: Array  # (3,) fixed rate at the last keyframe, r_{n-2} / dt_{n-2}
    k: tuple[Array, Array, Array]  # (n - 1,) each: _quadratic_coeffs(r)


def _quadratic_coeffs(r: Array) -> tuple[Array, Array, Array]:
    """k1, k2, k3 of the quadratic term, from J_r = I - c1 [r]x + c2 [r]x^2 (c of t^2).

    d/dt J_r(r) applied to r' is 2 (r . r') (-c1' [r]x + c2' [r]x^2) r' + c2 r' x (r x r')
    ([r']x r' = 0), so k1 = -2 c1', k2 = 2 c2', k3 = c2 with ' = d/d(t^2): scipy's
    (2 (1 - cos t) - t sin t) / t^4, (3 sin t - 2 t - t cos t) / t^5, (t - sin t) / t^3.
    """
    x = jnp.sum(r * r, axis=-1)
    ones = jnp.ones_like(x)
    _, dc1 = jax.jvp(versine_over_sq, (x,), (ones,))
    c2, dc2 = jax.jvp(sin_remainder_over_cube, (x,), (ones,))
    return -2.0 * dc1, 2.0 * dc2, c2


def _quadratic_term(r: Array, v: Array, k: tuple[Array, Array, Array]) -> Array:
    """(d/ds J_r(r + s v))|_{s=0} v: the part of d/dt (J_r(r) r') quadratic in r' = v.

    ``k`` is ``_quadratic_coeffs(r)`` (computed once per keyframe interval).
    """
    k1, k2, k3 = k
    dp = jnp.sum(r * v, axis=-1, keepdims=True)
    cp = cross(r, v)
    return dp * (k1[..., None] * cp + k2[..., None] * cross(r, cp)) + k3[..., None] * cross(v, cp)


def _quadratic_jacobian(r: Array, v: Array, k: tuple[Array, Array, Array]) -> Array:
    """d _quadratic_term(r, v) / dv, shape (..., 3, 3).

    With q(v) = (r . v)(k1 r x v + k2 r x (r x v)) + k3 (r (v . v) - v (r . v)).
    """
    k1, k2, k3 = (c[..., None, None] for c in k)
    dp = jnp.sum(r * v, axis=-1)[..., None, None]
    cp = cross(r, v)
    R1 = hat_raw(r)
    R2 = R1 @ R1
    outer = lambda a, b: a[..., :, None] * b[..., None, :]  # noqa: E731
    eye = jnp.eye(3, dtype=r.dtype)[None]
    return (
        k1 * (outer(cp, r) + dp * R1)
        + k2 * (outer(cross(r, cp), r) + dp * R2)
        + k3 * (2.0 * outer(r, v) - outer(v, r) - dp * eye)
    )


def _head(k: tuple[Array, Array, Array], m: int) -> tuple[Array, Array, Array]:
    return k[0][:m], k[1][:m], k[2][:m]


def _blocks(s: _System) -> tuple[Array, Array, Array]:
    """The linear part of the conditions: lower, diagonal (scalar) and upper coefficients.

    Row j (the rate w_{j+1} of interior keyframe j + 1) reads
    lower_j w_j + d_j w_{j+1} + upper_j w_{j+2} + quadratic_j(w_{j+1}) = rhs_j,
    with scipy's scaling; lower_0 and upper_{m-1} multiply the fixed end rates.
    """
    inv = 1.0 / s.dt
    m = s.dt.shape[0] - 1
    lower = 2.0 * s.jr[:m] * inv[:m, None, None]
    upper = 2.0 * s.ji[1:] * inv[1:, None, None]
    diag = 4.0 * (inv[:-1] + inv[1:])
    return lower, diag, upper


def _residual(w: Array, s: _System) -> Array:
    """Continuity conditions at the interior keyframes for their rates w, shape (m, 3)."""
    lower, diag, upper = _blocks(s)
    m = w.shape[0]
    inv_sq = (1.0 / s.dt) ** 2
    rhs = 6.0 * (s.r[:-1] * inv_sq[:-1, None] + s.r[1:] * inv_sq[1:, None])
    prev = jnp.concatenate([s.first[None], w[:-1]])
    nxt = jnp.concatenate([w[1:], s.last[None]])
    quad = _quadratic_term(s.r[:m], matvec_raw(s.ji[:m], w), _head(s.k, m))
    return diag[:, None] * w + matvec_raw(lower, prev) + matvec_raw(upper, nxt) + quad - rhs


def _jacobian(w: Array, s: _System) -> tuple[Array, Array, Array]:
    """Blocks of d residual / d w: block tridiagonal, the quadratic term only on the diagonal."""
    lower, diag, upper = _blocks(s)
    m = w.shape[0]

    ji = s.ji[:m]
    dquad = _quadratic_jacobian(s.r[:m], matvec_raw(ji, w), _head(s.k, m)) @ ji
    eye = jnp.eye(3, dtype=w.dtype)
    return lower, diag[:, None, None] * eye[None] + dquad, upper


def _inv3(A: Array) -> Array:
    """Inverse of 3x3 matrices by cofactors (the diagonal blocks here are well conditioned)."""
    a0, a1, a2 = A[..., 0, :], A[..., 1, :], A[..., 2, :]
    cols = [cross(a1, a2), cross(a2, a0), cross(a0, a1)]
    det = jnp.sum(a0 * cols[0], axis=-1)
    return jnp.stack(cols, axis=-1) / det[..., None, None]


def _block_tridiagonal_solve(lower: Array, diag: Array, upper: Array, b: Array) -> Array:
    """x with lower_j x_{j-1} + diag_j x_j + upper_j x_{j+1} = b_j (block Thomas).

    Without pivoting: the system is block diagonally dominant (|J_r| <= 1 and
    |J_r^-1| <= pi / 2 on rotation vectors of norm <= pi, so 2 (1 + pi / 2) < 4 per row
    against the diagonal's 4), so elimination is stable.
    """
    m = b.shape[0]
    lower = lower.at[0].set(0.0)
    upper = upper.at[m - 1].set(0.0)

    def forward(carry: tuple[Array, Array], blocks: tuple[Array, ...]):
        c_prev, y_prev = carry
        low, dia, up, bj = blocks
        pivot_inv = _inv3(dia - low @ c_prev)
        c = pivot_inv @ up
        y = pivot_inv @ (bj - low @ y_prev)
        return (c, y), (c, y)

    init = (jnp.zeros((3, 3), b.dtype), jnp.zeros((3,), b.dtype))
    _, (c, y) = jax.lax.scan(forward, init, (lower, diag, upper, b))

    def backward(x_next: Array, cy: tuple[Array, Array]):
        cj, yj = cy
        x = yj - cj @ x_next
        return x, x

    _, x = jax.lax.scan(backward, jnp.zeros((3,), b.dtype), (c, y), reverse=True)
    return x


def _newton_step(w: Array, s: _System) -> Array:
    return w - _block_tridiagonal_solve(*_jacobian(w, s), _residual(w, s))


def _newton_body(state: tuple[Array, Array, Array, _System]):
    it, w, _, s = state
    w_new = _newton_step(w, s)
    # Quadratic convergence: a step below sqrt(eps) leaves an error near eps.
    tol = float(np.sqrt(eps(w)))
    moving = jnp.any(jnp.abs(w_new - w) > tol * (1.0 + jnp.abs(w_new)))
    return it + 1, w_new, moving, s


def _newton_cond(state: tuple[Array, Array, Array, _System]) -> Array:
    it, _, moving, _ = state
    return (it < _MAX_NEWTON) & moving


def _interior_rates(s: _System) -> Array:
    """The rates at the interior keyframes that make the spline C2, shape (n - 2, 3).

    Newton to convergence on inputs cut from the gradient, then one more step with the
    Jacobian held fixed: at the solution that step's derivative is the implicit one,
    -J^-1 d(residual)/d(inputs), in forward and reverse mode alike.
    """
    frozen = jax.tree_util.tree_map(jax.lax.stop_gradient, s)
    w0 = frozen.r[:-1] / frozen.dt[:-1, None]  # scipy's starting point
    state = (jnp.array(0), w0, jnp.array(True), frozen)
    _, w_bar, _, _ = jax.lax.while_loop(_newton_cond, _newton_body, state)
    return w_bar - _block_tridiagonal_solve(*_jacobian(w_bar, frozen), _residual(w_bar, s))


def _spline_coefficients(times: Array, rotations: Array, increasing: Array) -> tuple[Array, ...]:
    """Cubic coefficients (c3, c2, c1) of the rotation vector on each interval, (n - 1, 3) each.

    r_i(tau) = ((c3 tau + c2) tau + c1) tau, with r_i(dt_i) = log(R_i^T R_{i+1}), r_i'(0) the
    rate at keyframe i and r_i'(dt_i) = J_r(r_i)^-1 (rate at keyframe i + 1).
    """
    dt, r = _segments(times, rotations, increasing)
    jr, ji = right_jacobian_raw(r), right_jacobian_inverse_raw(r)
    s = _System(dt, r, jr, ji, r[0] / dt[0], r[-1] / dt[-1], _quadratic_coeffs(r))
    if r.shape[0] == 1:  # two keyframes: constant rate, scipy's slerp
        start, end = s.first[None], s.last[None]
    else:
        w = _interior_rates(s)
        start = jnp.concatenate([s.first[None], w])
        end = matvec_raw(s.ji, jnp.concatenate([w, s.last[None]]))
    h = dt[:, None]
    c3 = (-2.0 * r + h * start + h * end) / h**3
    c2 = (3.0 * r - 2.0 * h * start - h * end) / h**2
    return c3, c2, start


def rotation_spline(
    times: Real[ArrayLike, " k"],
    rotations: Real[ArrayLike, "k 3 3"],
    t: Real[ArrayLike, "*batch"],
) -> tuple[Float[Array, "*batch 3 3"], Float[Array, "*batch 3"], Float[Array, "*batch 3"]]:
    r"""C2 cubic rotation spline through keyframes (scipy's ``RotationSpline``).

    On [t_i, t_{i+1}] the rotation is R_i exp(r_i(t - t_i)) with r_i a cubic rotation
    vector, r_i(0) = 0 and r_i(t_{i+1} - t_i) = log(R_i^T R_{i+1}); the angular rates at
    the interior keyframes make rate and acceleration continuous, and the end rates are
    those of the end intervals' geodesics (scipy's choice). The rate w = J_r(r) r' is in
    the body frame, R^T dR/dt = hat(w) (scipy's ``spline(t, 1)``), and the acceleration
    is dw/dt (``spline(t, 2)``). The rates solve a nonlinear block-tridiagonal system by
    Newton's method to rounding, where scipy stops its fixed-point iteration at a
    relative change of 1e-9 or after 10 steps; the two agree to rounding where scipy's
    iteration has converged. Like scipy, queries outside [t_0, t_{k-1}] extrapolate the
    end cubics; a query at an interior keyframe uses the interval starting there. Traced
    times that are not strictly increasing give NaN (concrete ones raise ``ValueError``);
    a NaN keyframe makes the whole spline NaN (the rates couple all keyframes).
    Differentiable in the rotations, the times and the query times; the solve for the
    rates is differentiated implicitly.

    Args:
        times: keyframe times, shape (k,), k >= 2, strictly increasing.
        rotations: keyframe rotation matrices, shape (k, 3, 3).
        t: query times, any shape (...). Pass all of them in one call: the rates are
            solved once per call.

    Returns:
        (R, angular_rate, angular_acceleration): shapes (..., 3, 3), (..., 3), (..., 3).

    References:
        "Smooth Attitude Interpolation" (2019), the note cited by scipy's
        ``RotationSpline``: github.com/scipy/scipy/files/2932755/attitude_interpolation.pdf

    Examples:
        >>> times = jnp.array([0.0, 1.0, 2.0])
        >>> rotations = so3.rz(jnp.array([0.0, 1.0, 2.0]))
        >>> R, rate, accel = so3.rotation_spline(times, rotations, jnp.array([0.5, 1.5]))
        >>> print(so3.log(R).round(4))
        [[0.  0.  0.5]
         [0.  0.  1.5]]
        >>> print(rate.round(4))
        [[0. 0. 1.]
         [0. 0. 1.]]
    """
    times, rotations, t, increasing, dtype = _prepare_keyframes(
        "rotation_spline", times, rotations, t
    )
    c3, c2, c1 = _spline_coefficients(times, rotations, increasing)
    k = times.shape[0]
    # side="right": the interval [t_i, t_{i+1}) starts at t_i (scipy's PPoly); beyond the
    # ends the end intervals extrapolate.
    i = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, k - 2)
    tau = (t - times[i])[..., None]
    a3, a2, a1 = c3[i], c2[i], c1[i]
    rv = ((a3 * tau + a2) * tau + a1) * tau
    rd = (3.0 * a3 * tau + 2.0 * a2) * tau + a1
    rdd = 6.0 * a3 * tau + 2.0 * a2
    R = matmul_raw(rotations[i], exp_raw(rv))
    jr = right_jacobian_raw(rv)
    rate = matvec_raw(jr, rd)
    accel = matvec_raw(jr, rdd) + _quadratic_term(rv, rd, _quadratic_coeffs(rv))
    bad = ~increasing
    R = jnp.where(bad, jnp.nan, R)
    rate = jnp.where(bad, jnp.nan, rate)
    accel = jnp.where(bad, jnp.nan, accel)
    return R.astype(dtype), rate.astype(dtype), accel.astype(dtype)
