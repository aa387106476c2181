r"""Pose fitting with the linearised rotation Jacobian inside optimistix.

Two problems, one solver:

- 3D-3D (``fit_rigid``): the (R, t) minimising sum_i w_i rho(|R p_i + t - q_i|^2);
- camera pose, PnP (``fit_camera_pose``): the (R, t) minimising
  sum_i w_i rho(|project(R X_i + t) - uv_i|^2), X_cam = R X + t as in the seed lecture,
  for a pinhole (``pinhole``), BAL's radial camera (``bal_project``) or any
  differentiable camera model.

The unknown rotation is not a vector, and optimistix updates its unknown ``y`` by plain
addition, y <- y + step. So the solver works on a tangent increment y = (w, dt) around a
reference pose (R0, t0): R = exp(w) R0 = lplus(R0, w), t = t0 + dt. The rotation enters
through a ``jax.custom_jvp`` (``retract`` on matrices, tangent hat(dw) @ R; the solver uses
its pointwise form ``rotate_points``, tangent apply_jacobian(R, p) dw), so that the
Jacobian of a residual R p + t - q with respect to w at w = 0 is exactly the seed
lecture's linearised rotation R(w) v ≈ v + w x v: d(R p)/dw = -[R0 p]x =
``so3jax.apply_jacobian(R0, p)``, in forward and reverse mode, with no Taylor
coefficients differentiated and nothing divided by |w|.

Why re-centre: hat(dw) @ R is the derivative of exp(w) R0 only at w = 0. Away from 0
the true derivative is hat(J_l(w) dw) @ R (J_l the left Jacobian), so after a step of
size |w| the linearisation optimistix sees is wrong by O(|w|): Gauss-Newton and
Levenberg-Marquardt lose their fast convergence, and starts near 180 degrees, where
J_l(w) is nearly singular, fail. After every inner solve the increment is folded into
the reference, R0 <- exp(w) R0, t0 <- t0 + dt, and a fresh solve starts from w = 0,
where the Jacobian is exact again. A ``lax.while_loop`` repeats this until the
re-centring step falls below a tolerance. (The fixed points are right either way:
the wrong Jacobian differs from the true one by the invertible factor J_l(w), so
J^T r = 0 at the same points; only the path to them suffers.) Measured by
benchmarks/bench_pose_fitting.py on 3D-3D problems from 179 degrees: re-centred, all
200 agree with the closed form to 4e-12 degrees after 20 steps (median, max 21); one
solve without re-centring, none does after 300 steps (worst 79 degrees off).

Since the Jacobian is exact only at w = 0, the inner solves are short (3 steps: the
evaluation at w = 0 and two steps) and re-centre often. The trust-region step size
(1 / damping) is carried from one inner solve to the next, so that re-centring does not
reset the damping. Levenberg-Marquardt accepts steps by comparing costs, which rounding
blurs within ~sqrt(eps) of the minimum (every step is then rejected, the solve stalls),
so it only runs to a loose tolerance (1e-4 rad in float64, 1e-3 in float32, or a stall
right after a re-centring below 1e-2 rad); then two Gauss-Newton steps from w = 0
(``polish``) take the last digits, and convergence is declared only if the next
Gauss-Newton step, proposed and not taken, is below that tolerance (a gradient test,
not a cost comparison): 3D-3D fits agree with Kabsch to ~1e-11 degrees in float64.
Each damped step solves the 6x6 normal equations by Cholesky
(``lineax.Normal(lineax.Cholesky())``) instead of a QR of the (3n + 6) x 6 system.

Speed, measured by benchmarks/bench_pose_fitting.py on this project's 2-core CPU
machine (shared, so ratios are taken within one run): 1000 problems of 100 points from
90 degrees, float64, take 8 Levenberg-Marquardt steps (max 9) in 3 re-centrings plus
the polish, about 0.2-0.33 ms of CPU per problem, 7-17x less than
``scipy.optimize.least_squares`` on the same residual (2-4 ms), which stops ~1e-7
degrees from the closed form. Each step costs ~20-30 us per problem (the
linearisation, the Jacobian materialised from 6 JVPs, the trust-region bookkeeping);
the closed form (``so3jax.umeyama``) is 20-30x faster still.

Robust losses rho(s) of the squared residual norm s (Huber, Cauchy, with a scale c)
enter as a reweighted residual r sqrt(rho(s) / s), whose sum of squares is the robust
cost sum rho(s); rho(s) / s is smooth at s = 0 through the double-``where`` pattern.

Everything is a pure function: it runs eagerly, under ``jax.jit``, and under
``jax.vmap`` over a batch of independent problems; leading batch axes of the inputs
are batched internally. Each problem reports its own success (``throw=False``):
a problem that does not converge, becomes non-finite, or (camera) ends with points
behind the camera, is flagged, not crashed.

Run ``python examples/pose_fitting.py`` for the demo: a synthetic batch with noise,
20% outliers and starts 90 and 179 degrees away; the cameras of a BAL bundle-adjustment
problem from the gtsam wheel; a printed summary and ``examples/figures/pose_fitting.png``.

References:
    Solà, Deray, Atchuthan, "A micro Lie theory for state estimation in robotics",
    arXiv:1812.01537 (2018), Sec. IV (Jacobians on the left/right), Eq. (143)-(146).
    Agarwal, Snavely, Seitz, Szeliski, "Bundle adjustment in the large", ECCV 2010
    (the BAL format and camera model).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jax import Array
from jax.typing import ArrayLike

import so3jax as so3

# ---------------------------------------------------------------------------
# The retraction and its linearised Jacobian
# ---------------------------------------------------------------------------


@jax.custom_jvp
def retract(R0: Array, w: Array) -> Array:
    r"""The rotation exp(w) R0 (``so3jax.lplus``), with the tangent hat(dw) @ R.

    d/dw [exp(w) R0] at w = 0 is exactly hat(dw) R0, so every residual built on
    ``retract`` has the w-Jacobian ``so3jax.apply_jacobian(R0, p) = -[R0 p]x`` at w = 0.
    Away from w = 0 the tangent is the left-trivialised one (the true derivative has
    an extra J_l(w)); the solvers below therefore re-centre to w = 0 between solves.

    Args:
        R0: reference rotations, shape (..., 3, 3).
        w: rotation increments in the world frame, radians, shape (..., 3).

    Returns:
        exp(w) R0, shape (..., 3, 3).
    """
    return so3.lplus(R0, w)


@retract.defjvp
def _retract_jvp(primals, tangents):
    R0, w = primals
    dR0, dw = tangents
    R = so3.lplus(R0, w)
    return R, so3.hat(dw) @ R + so3.exp(w) @ dR0


@jax.custom_jvp
def rotate_points(R0: Array, w: Array, P: Array) -> Array:
    r"""Points rotated by exp(w) R0, with the tangent apply_jacobian(R, p) dw.

    The same linearisation as ``retract``, attached to the rotated points instead of
    the matrix: the w-tangent is literally ``so3jax.apply_jacobian(R, p) @ dw``
    (= dw x R p). Both forward mode (jacfwd, optimistix's default) and reverse mode
    (jacrev) then give exactly apply_jacobian(R0, p_i) at w = 0, bit for bit; the
    matrix rule hat(dw) @ R transposes, in reverse mode, into dot products summed in
    another order (1 ulp off in float32). It also skips a 3x3 matrix tangent.

    Args:
        R0: reference rotation, shape (3, 3).
        w: rotation increment, shape (3,).
        P: points, shape (n, 3).

    Returns:
        exp(w) R0 p_i, shape (n, 3).
    """
    return so3.apply(so3.lplus(R0, w), P)


def _is_zero(tangent) -> bool:
    return isinstance(tangent, jax.custom_derivatives.SymbolicZero)


def _rotate_points_jvp(primals, tangents):
    R0, w, P = primals
    dR0, dw, dP = tangents
    R = so3.lplus(R0, w)
    RP = so3.apply(R, P)
    # Symbolic zeros skip the terms of inputs not being differentiated (R0 and P
    # inside the solver): the linearised residual is then just J dw + dt.
    tangent = jnp.zeros_like(RP)
    if not _is_zero(dw):
        tangent = tangent + jnp.einsum("nij,j->ni", so3.apply_jacobian(R, P), dw)
    if not _is_zero(dP):
        tangent = tangent + so3.apply(R, dP)
    if not _is_zero(dR0):
        tangent = tangent + so3.apply(so3.compose(so3.exp(w), dR0), P)
    return RP, tangent


rotate_points.defjvp(_rotate_points_jvp, symbolic_zeros=True)


def rigid_residuals(w: Array, dt: Array, R0: Array, t0: Array, P: Array, Q: Array) -> Array:
    r"""3D-3D residuals r_i = exp(w) R0 p_i + t0 + dt - q_i of one problem.

    Their Jacobian at w = 0 is [apply_jacobian(R0, p_i), I] = [-[R0 p_i]x, I].

    Args:
        w, dt: tangent increments, shape (3,) each.
        R0, t0: reference pose, shapes (3, 3), (3,).
        P, Q: corresponding points, shape (n, 3) each.

    Returns:
        Residual vectors, shape (n, 3).
    """
    return rotate_points(R0, w, P) + (t0 + dt)[None, :] - Q


def camera_residuals(
    w: Array,
    dt: Array,
    R0: Array,
    t0: Array,
    X: Array,
    uv: Array,
    project: Callable[[Array, Any], Array],
    camera: Any,
) -> Array:
    r"""Reprojection residuals r_i = project(exp(w) R0 X_i + t0 + dt, camera) - uv_i.

    By the chain rule their w-Jacobian at w = 0 is d project / dP @ apply_jacobian(R0, X_i).

    Args:
        w, dt: tangent increments, shape (3,) each.
        R0, t0: reference world-to-camera pose, shapes (3, 3), (3,).
        X: world points, shape (n, 3).
        uv: observed image points, shape (n, 2).
        project: camera model, ``project(P_cam (n, 3), camera) -> (n, 2)``.
        camera: the camera model's parameters (any pytree).

    Returns:
        Residual vectors, shape (n, 2).
    """
    return project(rotate_points(R0, w, X) + (t0 + dt)[None, :], camera) - uv


# ---------------------------------------------------------------------------
# Camera models
# ---------------------------------------------------------------------------


def pinhole(P: Array, intrinsics: Array | None = None) -> Array:
    r"""Pinhole camera looking down +z: u = fx x / z + cx, v = fy y / z + cy.

    Args:
        P: points in the camera frame, shape (..., 3).
        intrinsics: (fx, fy, cx, cy), shape (4,); None means (1, 1, 0, 0)
            (normalised image coordinates).

    Returns:
        Image points, shape (..., 2). Points with z <= 0 give finite or infinite values
        (no guard): ``fit_camera_pose`` flags them through its cheirality check.
    """
    xy = P[..., :2] / P[..., 2:3]
    if intrinsics is None:
        return xy
    f = jnp.broadcast_to(intrinsics[:2], xy.shape)
    c = jnp.broadcast_to(intrinsics[2:], xy.shape)
    return xy * f + c


def pinhole_in_front(P: Array) -> Array:
    """Cheirality of ``pinhole``: z > 0. Shape (..., 3) -> (...)."""
    return P[..., 2] > 0


def bal_project(P: Array, camera: Array) -> Array:
    r"""BAL's camera model (Bundler convention, the camera looks down -z).

    p = -P_xy / P_z, pixel = f (1 + k1 |p|^2 + k2 |p|^4) p.

    Args:
        P: points in the camera frame, shape (..., 3).
        camera: (f, k1, k2), shape (3,).

    Returns:
        Pixel coordinates relative to the image centre, shape (..., 2).

    References:
        Agarwal et al. 2010, https://grail.cs.washington.edu/projects/bal/
    """
    p = -P[..., :2] / P[..., 2:3]
    r2 = jnp.sum(p * p, axis=-1, keepdims=True)
    f, k1, k2 = camera[0], camera[1], camera[2]
    return f * (1 + k1 * r2 + k2 * r2 * r2) * p


def bal_in_front(P: Array) -> Array:
    """Cheirality of ``bal_project``: z < 0. Shape (..., 3) -> (...)."""
    return P[..., 2] < 0


# ---------------------------------------------------------------------------
# Robust losses
# ---------------------------------------------------------------------------

ROBUST_LOSSES = (None, "none", "huber", "cauchy")


def rho_over_s(s: Array, rho: str | None, scale: float | Array) -> Array:
    r"""rho(s) / s for the squared residual norm s >= 0; smooth at s = 0.

    none: rho(s) = s. Huber: rho(s) = s for s <= c^2, 2 c sqrt(s) - c^2 beyond.
    Cauchy: rho(s) = c^2 log(1 + s / c^2); rho/s = log1p(u)/u, u = s/c^2, with a
    Taylor branch 1 - u/2 + u^2/3 - u^3/4 + u^4/5 below u = eps^(1/4) (double ``where``,
    so values and derivatives stay finite at s = 0). Same rho as
    ``scipy.optimize.least_squares(loss=..., f_scale=c)`` up to its factor 1/2.

    Args:
        s: squared residual norms, shape (...).
        rho: None/"none", "huber" or "cauchy".
        scale: c, in the residual's units.

    Returns:
        rho(s) / s, shape (...), in (0, 1].
    """
    if rho is None or rho == "none":
        return jnp.ones_like(s)
    c2 = jnp.asarray(scale, s.dtype) ** 2
    if rho == "huber":
        inlier = s <= c2
        s_safe = jnp.where(inlier, c2, s)
        return jnp.where(inlier, 1.0, 2.0 * jnp.sqrt(c2 / s_safe) - c2 / s_safe)
    if rho == "cauchy":
        u = s / c2
        small = u < float(jnp.finfo(s.dtype).eps) ** 0.25
        u_safe = jnp.where(small, 1.0, u)
        taylor = 1.0 - u * (1 / 2 - u * (1 / 3 - u * (1 / 4 - u / 5)))
        return jnp.where(small, taylor, jnp.log1p(u_safe) / u_safe)
    raise ValueError(f"rho must be one of {ROBUST_LOSSES}, got {rho!r}")


# ---------------------------------------------------------------------------
# The solver
# ---------------------------------------------------------------------------


class FitInfo(NamedTuple):
    """Per-problem report of a fit (each field has the problems' batch shape).

    success: converged, finite, and (camera) every weighted point in front of the camera.
    result: an optimistix ``RESULTS`` item: ``successful``; ``nonlinear_max_steps_reached``
        (no convergence within ``max_outer`` re-centrings); ``nonfinite``; or
        ``nonlinear_divergence`` (converged to a pose that fails the cheirality check).
    steps: Levenberg-Marquardt steps, summed over all inner solves.
    recentres: number of inner solves (re-centrings).
    cost: final cost sum_i w_i rho(|r_i|^2).
    """

    success: Array
    result: Any
    steps: Array
    recentres: Array
    cost: Array


class _TrustRegion(optx.ClassicalTrustRegion):
    """optimistix's classical trust region with a given initial step size, in y's dtype.

    Two changes to the stock search of ``LevenbergMarquardt``: (1) its initial step size
    (1 / damping) is a float64 scalar when ``jax_enable_x64`` is on, which breaks float32
    problems (mismatched linear operator structure): it is cast to y's dtype; (2) it can
    start from the step size an earlier solve ended with, so that re-centring does not
    reset the damping (a reset damping may be far too small for residuals in pixels,
    and every step of a short inner solve is then rejected).
    """

    initial_step_size: Any = 1.0

    def init(self, y, f_info_struct):
        state = super().init(y, f_info_struct)
        dtype = jnp.result_type(*jax.tree_util.tree_leaves(y))
        step = jnp.asarray(self.initial_step_size).astype(dtype)
        return eqx.tree_at(lambda s: s.step_size, state, step)


def levenberg_marquardt(
    rtol: float, atol: float, initial_step_size: Any = 1.0
) -> optx.LevenbergMarquardt:
    """optimistix ``LevenbergMarquardt`` that works on float32 problems under x64 and
    starts from a given trust-region step size (1 / damping)."""
    search = _TrustRegion(initial_step_size=initial_step_size)
    solver = optx.LevenbergMarquardt(rtol, atol, linear_solver=LINEAR_SOLVER)
    return eqx.tree_at(lambda s: s.search, solver, search)


def inner_tol(dtype, tol: float) -> float:
    """Tolerance of the Levenberg-Marquardt phase and of the final convergence test:
    1e-4 (float64) or 1e-3 (float32) rad, above the rounding level of cost
    comparisons (~sqrt(eps)), and never below ``tol``."""
    return max(tol, 1e-4 if jnp.dtype(dtype) == jnp.float64 else 1e-3)


# A stall (every step of an inner solve rejected) counts as reaching the basin only
# after a re-centring smaller than this (radians): well inside Gauss-Newton's
# quadratic range.
STALL = 1e-2

# The damped step is the least-squares solution of [J; sqrt(lambda) I] x = [r; 0]. With
# 6 unknowns its normal equations are a 6x6 Cholesky solve; lineax's default for
# Levenberg-Marquardt, QR, factors the whole (3n + 6) x 6 matrix every step.
LINEAR_SOLVER = lx.Normal(lx.Cholesky())


def default_tol(dtype) -> float:
    """Re-centring and inner tolerance: 1e-10 in float64, 1e-6 in float32."""
    return 1e-10 if jnp.dtype(dtype) == jnp.float64 else 1e-6


def _fit_one(residual_fn, R0, t0, data, weights, extra_ok, cfg):
    """Re-centred Levenberg-Marquardt for one problem (vmapped by the callers)."""
    rho, scale, tol, max_steps, max_outer, polish = cfg
    dtype = R0.dtype
    itol = inner_tol(dtype, tol)
    gn = optx.GaussNewton(tol, tol, linear_solver=LINEAR_SOLVER)
    zero = jnp.zeros(3, dtype)

    def robust(r):
        s = jnp.sum(r * r, axis=-1)
        return r * jnp.sqrt(weights * rho_over_s(s, rho, scale))[:, None]

    def fn(y, args):
        R_ref, t_ref = args
        return robust(residual_fn(y[0], y[1], R_ref, t_ref, data))

    def recentre(solver, steps, R, t):
        sol = optx.least_squares(fn, solver, (zero, zero), (R, t), max_steps=steps, throw=False)
        w, dt = sol.value
        finite = jnp.all(jnp.isfinite(w)) & jnp.all(jnp.isfinite(dt))
        R_new = jnp.where(finite, so3.lplus(R, w), R)
        t_new = jnp.where(finite, t + dt, t)
        return R_new, t_new, finite, sol

    def cost_of(R, t):
        r = residual_fn(zero, zero, R, t, data)
        s = jnp.sum(r * r, axis=-1)
        return jnp.sum(weights * s * rho_over_s(s, rho, scale))

    def is_small(w, dt, t, eps):
        return (jnp.linalg.norm(w) <= eps) & (jnp.linalg.norm(dt) <= eps * (1 + jnp.linalg.norm(t)))

    def cond(carry):
        k, done = carry[2], carry[4]
        return (k < max_outer) & ~done

    def body(carry):
        R, t, k, steps, done, bad, step_size, last = carry
        lm = levenberg_marquardt(itol, itol, step_size)
        R, t, finite, sol = recentre(lm, max_steps, R, t)
        w, dt = sol.value
        # A small increment means the basin is reached if the solve terminated by its
        # own criterion, or moved at all: an increment of exactly zero from a solve that
        # hit max_steps means every step was rejected (damping still too low).
        moved = jnp.any(w != 0) | jnp.any(dt != 0)
        small = is_small(w, dt, t, itol) & ((sol.result == optx.RESULTS.successful) | moved)
        # Every step rejected right after a small re-centring: the cost cannot resolve
        # the remaining error (rounding); hand over to Gauss-Newton, whose own test
        # below decides convergence.
        stalled = ~moved & (last <= STALL)
        n = sol.stats["num_steps"].astype(jnp.int32)
        step_size = jnp.clip(sol.state.search_state.step_size, 1e-12, 1e12).astype(dtype)
        last = jnp.where(moved, jnp.linalg.norm(w), last)
        return R, t, k + 1, steps + n, small | stalled | ~finite, ~finite, step_size, last

    i0 = jnp.array(0, jnp.int32)
    init = (R0, t0, i0, i0, jnp.array(False), jnp.array(False), jnp.array(1.0, dtype))
    init = init + (jnp.array(jnp.inf, dtype),)
    R, t, k, steps, done, bad, _, _ = jax.lax.while_loop(cond, body, init)
    converged = done & ~bad
    # Levenberg-Marquardt accepts a step by comparing costs, which float rounding blurs
    # within ~sqrt(eps) of the minimum: it stops at the loose ``itol``. Gauss-Newton
    # steps from w = 0 (exact Jacobian) need no comparison and take the last digits;
    # so close to the minimum the Jacobian's O(|w|) error after the first is immaterial.
    # One solve of ``polish`` steps (max_steps counts the first evaluation); its last
    # proposed step, never taken, is the Gauss-Newton step at the answer: convergence
    # is declared only if that is below ``itol`` (a gradient test, not a cost one).
    if polish:
        R_p, t_p, finite, sol = recentre(gn, polish + 1, R, t)
        w_next, dt_next = (a - b for a, b in zip(sol.state.y_eval, sol.value, strict=True))
        near = finite & (jnp.linalg.norm(sol.value[0]) < 1e-3)
        converged = converged & near & is_small(w_next, dt_next, t_p, itol)
        # Gauss-Newton need not descend on a non-convex robust cost: keep the better
        # pose (up to rounding, which the polish is there to get below).
        slack = 1 + float(jnp.finfo(dtype).eps) ** 0.5
        use = near & (cost_of(R_p, t_p) <= slack * cost_of(R, t))
        R, t = jnp.where(use, R_p, R), jnp.where(use, t_p, t)
    cost = cost_of(R, t)
    finite = jnp.isfinite(cost) & ~bad
    geometric = extra_ok(R, t, data)
    success = converged & finite & geometric
    result = optx.RESULTS.where(
        success,
        optx.RESULTS.successful,
        optx.RESULTS.where(
            ~finite,
            optx.RESULTS.nonfinite,
            optx.RESULTS.where(
                converged,
                optx.RESULTS.nonlinear_divergence,
                optx.RESULTS.nonlinear_max_steps_reached,
            ),
        ),
    )
    return R, t, FitInfo(success, result, steps, k, cost)


def _batched(fn, batch: tuple[int, ...], args: tuple, core_ndims: tuple[int, ...], chunk: int):
    """Apply a one-problem function over the flattened leading batch axes.

    Problems are vmapped in chunks of ``chunk`` (``lax.map(..., batch_size=chunk)``): the
    working set of a chunk stays in cache, and a slow problem holds back only its own
    chunk, since a vmapped while loop runs until its slowest member stops (measured
    here on 256 problems of 100 points: chunks of 8 took 200-260 us of CPU per
    problem, chunks of 32 and a plain ``lax.map``, chunk = 1, 290-310 us).
    """
    if batch == ():
        return fn(*args)
    flat = [
        jnp.broadcast_to(a, batch + a.shape[a.ndim - k :]).reshape((-1,) + a.shape[a.ndim - k :])
        for a, k in zip(args, core_ndims, strict=True)
    ]
    size = flat[0].shape[0]
    if chunk == 1:
        out = jax.lax.map(lambda xs: fn(*xs), tuple(flat))
    elif size <= chunk:
        out = jax.vmap(fn)(*flat)
    else:
        out = jax.lax.map(lambda xs: fn(*xs), tuple(flat), batch_size=chunk)
    return jax.tree_util.tree_map(lambda x: x.reshape(batch + x.shape[1:]), out)


def _work_dtype(x: Array):
    dtype = x.dtype if jnp.issubdtype(x.dtype, jnp.floating) else jnp.zeros((), float).dtype
    work = jnp.float32 if jnp.dtype(dtype).itemsize < 4 else dtype
    return dtype, jnp.dtype(work)


def _check(fn: str, name: str, x: Array, trailing: tuple[int, ...]) -> None:
    if x.ndim < len(trailing) or any(
        want is not None and got != want
        for got, want in zip(x.shape[x.ndim - len(trailing) :], trailing, strict=True)
    ):
        shape = ", ".join("n" if k is None else str(k) for k in trailing)
        raise ValueError(
            f"{fn}: expected {name} of shape (..., {shape}), got shape {tuple(x.shape)}"
        )


def fit_rigid(
    P: ArrayLike,
    Q: ArrayLike,
    R0: ArrayLike | None = None,
    t0: ArrayLike | None = None,
    *,
    rho: str | None = None,
    scale: float = 1.0,
    weights: ArrayLike | None = None,
    tol: float | None = None,
    max_steps: int = 3,
    max_outer: int = 100,
    polish: int = 2,
    chunk: int = 8,
) -> tuple[Array, Array, FitInfo]:
    r"""Rigid 3D-3D alignment: argmin over (R, t) of sum_i w_i rho(|R p_i + t - q_i|^2).

    Levenberg-Marquardt (optimistix) over a tangent increment (w, dt) around the current
    pose, R = exp(w) R0 through ``rotate_points`` (Jacobian at w = 0:
    [apply_jacobian(R0, p_i), I]), re-centred R0 <- exp(w) R0 after each inner solve
    until the re-centring step is below ``tol`` (see the module docstring). With
    rho = None this is the least-squares problem that Kabsch/Umeyama solve in closed
    form; Huber and Cauchy make it robust to outliers.

    Args:
        P: source points, shape (..., n, 3).
        Q: target points, shape (..., n, 3).
        R0: initial rotation, shape (..., 3, 3); default identity.
        t0: initial translation, shape (..., 3); default mean(Q) - R0 mean(P)
            (the optimal translation for R0).
        rho: robust loss: None/"none", "huber" or "cauchy".
        scale: the loss's scale c, in the points' units.
        weights: per-point weights >= 0, shape (..., n); 0 masks a point (padding).
        tol: re-centring and inner tolerance; default 1e-10 (float64), 1e-6 (float32).
        max_steps: Levenberg-Marquardt evaluations per inner solve, the first at w = 0
            (few: a short solve keeps the increment, and the Jacobian's error, small).
        max_outer: maximum number of inner solves (re-centrings).
        polish: Gauss-Newton steps after convergence, for the last digits and the
            convergence test (0: none; convergence then rests on the cost-based test).
        chunk: problems vmapped together; larger batches are mapped chunk by chunk
            (1: a plain ``lax.map``, no vmap).

    Returns:
        (R, t, info): rotations (..., 3, 3), translations (..., 3) in the dtype of P
        (half precision is computed in float32), and a ``FitInfo`` of shape (...).
    """
    P, Q = jnp.asarray(P), jnp.asarray(Q)
    _check("fit_rigid", "P", P, (None, 3))
    _check("fit_rigid", "Q", Q, (None, 3))
    out_dtype, dtype = _work_dtype(P)
    P, Q = P.astype(dtype), Q.astype(dtype)
    n = P.shape[-2]
    if Q.shape[-2] != n:
        raise ValueError(f"fit_rigid: P and Q need the same n, got {P.shape} and {Q.shape}")
    R0 = so3.identity(dtype=dtype) if R0 is None else jnp.asarray(R0).astype(dtype)
    _check("fit_rigid", "R0", R0, (3, 3))
    w_pts = jnp.ones(n, dtype) if weights is None else jnp.asarray(weights).astype(dtype)
    _check("fit_rigid", "weights", w_pts, (n,))
    batch = jnp.broadcast_shapes(P.shape[:-2], Q.shape[:-2], R0.shape[:-2], w_pts.shape[:-1])
    if t0 is None:
        Pb, Qb, Rb, Wb = (
            jnp.broadcast_to(P, batch + (n, 3)),
            jnp.broadcast_to(Q, batch + (n, 3)),
            jnp.broadcast_to(R0, batch + (3, 3)),
            jnp.broadcast_to(w_pts, batch + (n,)),
        )
        wsum = jnp.maximum(jnp.sum(Wb, axis=-1, keepdims=True), 1e-30)
        mp = jnp.sum(Wb[..., None] * Pb, axis=-2) / wsum
        mq = jnp.sum(Wb[..., None] * Qb, axis=-2) / wsum
        t0 = mq - so3.apply(Rb, mp)
    t0 = jnp.asarray(t0).astype(dtype)
    _check("fit_rigid", "t0", t0, (3,))
    batch = jnp.broadcast_shapes(batch, t0.shape[:-1])
    tol = default_tol(dtype) if tol is None else tol
    cfg = (rho, scale, tol, max_steps, max_outer, polish)

    def one(P, Q, R0, t0, w_pts):
        return _fit_one(
            rigid_residuals_data, R0, t0, (P, Q), w_pts, lambda R, t, data: jnp.array(True), cfg
        )

    R, t, info = _batched(one, batch, (P, Q, R0, t0, w_pts), (2, 2, 2, 1, 1), chunk)
    return R.astype(out_dtype), t.astype(out_dtype), info._replace(cost=info.cost.astype(out_dtype))


def rigid_residuals_data(w, dt, R0, t0, data):
    """``rigid_residuals`` with the data (P, Q) packed in a tuple."""
    return rigid_residuals(w, dt, R0, t0, *data)


def fit_camera_pose(
    X: ArrayLike,
    uv: ArrayLike,
    project: Callable[[Array, Any], Array] = pinhole,
    camera: Any = None,
    R0: ArrayLike | None = None,
    t0: ArrayLike | None = None,
    *,
    in_front: Callable[[Array], Array] | None = None,
    rho: str | None = None,
    scale: float = 1.0,
    weights: ArrayLike | None = None,
    tol: float | None = None,
    max_steps: int = 3,
    max_outer: int = 100,
    polish: int = 2,
    chunk: int = 8,
) -> tuple[Array, Array, FitInfo]:
    r"""Camera pose from 2D-3D matches (PnP): argmin sum_i w_i rho(|pi(R X_i + t) - uv_i|^2).

    X_cam = R X + t (world to camera), pi = ``project(., camera)``. Same solver as
    ``fit_rigid``: Levenberg-Marquardt on (w, dt) with R = exp(w) R0 through
    ``rotate_points``, re-centred after each inner solve. A problem succeeds only if it
    converged, its cost is finite, and every point of positive weight ends in front of
    the camera (``in_front``): a pose that explains the image with the scene behind
    the camera is reported as a failure, not a success.

    Args:
        X: world points, shape (..., n, 3).
        uv: observed image points, shape (..., n, 2).
        project: camera model ``project(P_cam (n, 3), camera) -> (n, 2)``, any
            differentiable function; default ``pinhole``.
        camera: its parameters, shared by the whole batch (for per-problem cameras,
            ``jax.vmap`` this function). For ``pinhole``: (fx, fy, cx, cy) or None.
        R0: initial rotation, shape (..., 3, 3); default identity.
        t0: initial translation, shape (..., 3); default: the heuristic that puts the
            centroid of X on the optical axis, 3 rms radii of the cloud in front of the
            camera (+z for ``pinhole``; pass your own t0 for other models).
        in_front: cheirality test on camera-frame points (..., 3) -> (...); default
            ``pinhole_in_front`` (z > 0) for ``pinhole``, ``bal_in_front`` for
            ``bal_project``, none otherwise.
        rho, scale, weights, tol, max_steps, max_outer, polish, chunk: as in
            ``fit_rigid``; ``scale`` is in the units of uv (pixels).

    Returns:
        (R, t, info): rotations (..., 3, 3), translations (..., 3) in the dtype of X,
        and a ``FitInfo`` of shape (...).
    """
    X, uv = jnp.asarray(X), jnp.asarray(uv)
    _check("fit_camera_pose", "X", X, (None, 3))
    _check("fit_camera_pose", "uv", uv, (None, 2))
    out_dtype, dtype = _work_dtype(X)
    X, uv = X.astype(dtype), uv.astype(dtype)
    n = X.shape[-2]
    if uv.shape[-2] != n:
        raise ValueError(f"fit_camera_pose: X and uv need the same n, got {X.shape}, {uv.shape}")
    if camera is not None:
        camera = jax.tree_util.tree_map(lambda c: jnp.asarray(c).astype(dtype), camera)
    if in_front is None:
        in_front = {pinhole: pinhole_in_front, bal_project: bal_in_front}.get(
            project, lambda P: jnp.ones(P.shape[:-1], bool)
        )
    R0 = so3.identity(dtype=dtype) if R0 is None else jnp.asarray(R0).astype(dtype)
    _check("fit_camera_pose", "R0", R0, (3, 3))
    w_pts = jnp.ones(n, dtype) if weights is None else jnp.asarray(weights).astype(dtype)
    _check("fit_camera_pose", "weights", w_pts, (n,))
    batch = jnp.broadcast_shapes(X.shape[:-2], uv.shape[:-2], R0.shape[:-2], w_pts.shape[:-1])
    if t0 is None:
        Xb = jnp.broadcast_to(X, batch + (n, 3))
        Rb = jnp.broadcast_to(R0, batch + (3, 3))
        centroid = jnp.mean(Xb, axis=-2)
        radius = jnp.sqrt(jnp.mean(jnp.sum((Xb - centroid[..., None, :]) ** 2, axis=-1), -1))
        depth = jnp.stack([jnp.zeros_like(radius), jnp.zeros_like(radius), 3 * radius], -1)
        t0 = depth - so3.apply(Rb, centroid)
    t0 = jnp.asarray(t0).astype(dtype)
    _check("fit_camera_pose", "t0", t0, (3,))
    batch = jnp.broadcast_shapes(batch, t0.shape[:-1])
    tol = default_tol(dtype) if tol is None else tol
    cfg = (rho, scale, tol, max_steps, max_outer, polish)

    def residual_fn(w, dt, R0, t0, data):
        return camera_residuals(w, dt, R0, t0, data[0], data[1], project, camera)

    def one(X, uv, R0, t0, w_pts):
        def cheirality(R, t, data):
            front = in_front(data[0] @ R.T + t[None, :])
            return jnp.all(front | (w_pts <= 0))

        return _fit_one(residual_fn, R0, t0, (X, uv), w_pts, cheirality, cfg)

    R, t, info = _batched(one, batch, (X, uv, R0, t0, w_pts), (2, 2, 2, 1, 1), chunk)
    return R.astype(out_dtype), t.astype(out_dtype), info._replace(cost=info.cost.astype(out_dtype))


# ---------------------------------------------------------------------------
# Synthetic problems (numpy, float64)
# ---------------------------------------------------------------------------


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """Haar-uniform rotation matrices (n, 3, 3) from normalised Gaussian quaternions."""
    q = rng.normal(size=(n, 4))
    w, x, y, z = (q / np.linalg.norm(q, axis=-1, keepdims=True)).T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rotate_about_axis(rng: np.random.Generator, R: np.ndarray, degrees: float) -> np.ndarray:
    """exp(angle * a) R for random unit axes a: rotations exactly ``degrees`` away from R."""
    axis = rng.normal(size=R.shape[:-1])
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    K = np.zeros(R.shape)
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -axis[..., 2], axis[..., 1], -axis[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    a = np.radians(degrees)
    return (np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K) @ R


def make_rigid_problems(
    rng: np.random.Generator,
    batch: int,
    n: int,
    noise: float = 0.01,
    outlier_fraction: float = 0.0,
) -> dict[str, np.ndarray]:
    """3D-3D problems: q_i = R p_i + t + N(0, noise^2), a fraction replaced by gross outliers.

    Points p ~ N(0, I); outliers are uniform in [-3, 3]^3 around the true image of the
    cloud. Returns P, Q (batch, n, 3), R (batch, 3, 3), t (batch, 3), inlier (batch, n).
    """
    R = random_rotations(rng, batch)
    t = rng.normal(size=(batch, 3))
    P = rng.normal(size=(batch, n, 3))
    Q = np.einsum("bij,bnj->bni", R, P) + t[:, None, :] + noise * rng.normal(size=(batch, n, 3))
    inlier = np.ones((batch, n), bool)
    m = int(round(outlier_fraction * n))
    if m:
        for b in range(batch):
            idx = rng.choice(n, m, replace=False)
            inlier[b, idx] = False
            Q[b, idx] = t[b] + rng.uniform(-3, 3, size=(m, 3))
    return {"P": P, "Q": Q, "R": R, "t": t, "inlier": inlier}


def make_pnp_problems(
    rng: np.random.Generator,
    batch: int,
    n: int,
    noise_px: float = 1.0,
    intrinsics: tuple[float, float, float, float] = (500.0, 500.0, 320.0, 240.0),
) -> dict[str, np.ndarray]:
    """PnP problems: points in a box 2 x 2 x 2 at depth 4 to 6 in front of a pinhole camera.

    Returns world points X (batch, n, 3), pixels uv (batch, n, 2) with N(0, noise_px^2)
    noise, the world-to-camera pose R (batch, 3, 3), t (batch, 3), and the intrinsics.
    """
    R = random_rotations(rng, batch)
    t = rng.normal(size=(batch, 3))
    P_cam = rng.uniform([-1, -1, 4], [1, 1, 6], size=(batch, n, 3))
    X = np.einsum("bji,bnj->bni", R, P_cam - t[:, None, :])
    K = np.asarray(intrinsics)
    uv = P_cam[..., :2] / P_cam[..., 2:] * K[:2] + K[2:] + noise_px * rng.normal(size=(batch, n, 2))
    return {"X": X, "uv": uv, "R": R, "t": t, "intrinsics": K}


def start_about_centroid(
    rng: np.random.Generator, X: np.ndarray, R: np.ndarray, t: np.ndarray, degrees: float
) -> tuple[np.ndarray, np.ndarray]:
    """A start rotated ``degrees`` from (R, t) about the cloud's centroid.

    R0 = exp(angle a) R, t0 chosen so that R0 mean(X) + t0 = R mean(X) + t: the cloud
    stays where it was in the camera frame, only turned.
    """
    R0 = rotate_about_axis(rng, R, degrees)
    c = X.mean(axis=-2)
    t0 = np.einsum("bij,bj->bi", R, c) + t - np.einsum("bij,bj->bi", R0, c)
    return R0, t0


# ---------------------------------------------------------------------------
# Real data: the cameras of a BAL bundle-adjustment problem
# ---------------------------------------------------------------------------


def load_bal(path: str) -> dict[str, np.ndarray]:
    """Read a BAL file (Agarwal et al. 2010).

    Layout: "n_cameras n_points n_observations", then per observation
    "camera point x y", then 9 numbers per camera (Rodrigues rotation vector,
    translation, f, k1, k2), then 3 per point.

    Returns:
        camera_index, point_index (n_obs,), uv (n_obs, 2), rotvec (n_cam, 3),
        t (n_cam, 3), camera (n_cam, 3) = (f, k1, k2), points (n_pts, 3).
    """
    with open(path) as fh:
        tokens = fh.read().split()
    n_cam, n_pts, n_obs = (int(x) for x in tokens[:3])
    values = np.array(tokens[3:], dtype=np.float64)
    obs = values[: 4 * n_obs].reshape(n_obs, 4)
    cams = values[4 * n_obs : 4 * n_obs + 9 * n_cam].reshape(n_cam, 9)
    pts = values[4 * n_obs + 9 * n_cam : 4 * n_obs + 9 * n_cam + 3 * n_pts].reshape(n_pts, 3)
    return {
        "camera_index": obs[:, 0].astype(int),
        "point_index": obs[:, 1].astype(int),
        "uv": obs[:, 2:],
        "rotvec": cams[:, :3],
        "t": cams[:, 3:6],
        "camera": cams[:, 6:],
        "points": pts,
    }


def bal_pose_problems(bal: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """One PnP problem per camera, padded to the largest observation count.

    Returns X (n_cam, m, 3), uv (n_cam, m, 2), weights (n_cam, m) (0 = padding),
    R (n_cam, 3, 3) and t (n_cam, 3) of the file, camera (n_cam, 3).
    """
    n_cam = len(bal["rotvec"])
    counts = np.bincount(bal["camera_index"], minlength=n_cam)
    m = int(counts.max())
    X = np.zeros((n_cam, m, 3))
    uv = np.zeros((n_cam, m, 2))
    weights = np.zeros((n_cam, m))
    for c in range(n_cam):
        idx = np.flatnonzero(bal["camera_index"] == c)
        # Padding repeats the first observation with weight 0: finite wherever it is.
        idx = np.concatenate([idx, np.full(m - len(idx), idx[0])])
        X[c] = bal["points"][bal["point_index"][idx]]
        uv[c] = bal["uv"][idx]
        weights[c, : counts[c]] = 1.0
    R = np.asarray(so3.exp(jnp.asarray(bal["rotvec"])))
    return {"X": X, "uv": uv, "weights": weights, "R": R, "t": bal["t"], "camera": bal["camera"]}


def fit_bal_cameras(
    problems: dict[str, np.ndarray], R0: np.ndarray, t0: np.ndarray, **kwargs
) -> tuple[Array, Array, FitInfo]:
    """Each camera's pose from its observations and the file's points (vmap over cameras,
    each with its own (f, k1, k2)), with BAL's camera model."""

    def one(X, uv, weights, camera, R0, t0):
        return fit_camera_pose(X, uv, bal_project, camera, R0, t0, weights=weights, **kwargs)

    p = problems
    return jax.vmap(one)(p["X"], p["uv"], p["weights"], p["camera"], R0, t0)


# ---------------------------------------------------------------------------
# Demo
# ---------------------------------------------------------------------------


def _angle_deg(R1, R2) -> np.ndarray:
    """Angle of R1^T R2 in degrees, float64."""
    return np.degrees(np.asarray(so3.distance(jnp.asarray(R1, jnp.float64), jnp.asarray(R2))))


def _timed(fn, *args):
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - start


def _bal_path() -> str | None:
    try:
        import gtsam
    except ImportError:
        return None
    return gtsam.findExampleDataFile("dubrovnik-3-7-pre")


def main(batch: int = 128, n: int = 100, seed: int = 0) -> dict[str, Any]:
    """Synthetic 3D-3D and PnP batches, the BAL cameras, a summary and a PNG.

    Returns the figures printed, for the tests and the README.
    """
    jax.config.update("jax_enable_x64", True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(seed)
    summary: dict[str, Any] = {}
    print(f"3D-3D: {batch} problems of {n} points, noise 0.01 (cloud radius ~1.7)")

    # --- 3D-3D, clean: agreement with the closed form (Kabsch/Umeyama) -----------------
    clean = make_rigid_problems(rng, batch, n, noise=0.01)
    _, R_closed, _ = so3.umeyama(clean["Q"], clean["P"], with_scale=False)
    fit = jax.jit(fit_rigid)
    for start in (90.0, 179.0):
        R0 = rotate_about_axis(rng, clean["R"], start)
        (R, t, info), seconds = _timed(fit, clean["P"], clean["Q"], R0)
        final = _angle_deg(R, R_closed)
        diff = final.max()
        summary[f"rigid_{start:.0f}_vs_closed_deg"] = diff
        print(
            f"  start {start:5.1f} deg: {np.mean(info.success):.0%} converged, "
            f"max |fit - closed form| {diff:.1e} deg, LM steps median "
            f"{np.median(info.steps):.0f} max {np.max(info.steps)}, {seconds:.2f} s"
        )

    # --- 3D-3D, 20% gross outliers ----------------------------------------------------
    dirty = make_rigid_problems(rng, batch, n, noise=0.01, outlier_fraction=0.2)
    _, R_closed, _ = so3.umeyama(dirty["Q"], dirty["P"], with_scale=False)
    R0 = rotate_about_axis(rng, dirty["R"], 179.0)
    err_closed = _angle_deg(R_closed, dirty["R"])
    R_huber, t_huber, info_h = jax.jit(partial_fit(rho="huber", scale=0.05))(
        dirty["P"], dirty["Q"], R0
    )
    # Cauchy is not convex: start it from the Huber solution (from 179 degrees it can
    # stop in a local minimum).
    R_cauchy, _, info_c = jax.jit(partial_fit(rho="cauchy", scale=0.05))(
        dirty["P"], dirty["Q"], R_huber, t_huber
    )
    err_huber = _angle_deg(R_huber, dirty["R"])
    err_cauchy = _angle_deg(R_cauchy, dirty["R"])
    print("  20% outliers, start 179 deg, error to the truth in degrees (median / max):")
    for name, e, ok in [
        ("closed form", err_closed, None),
        ("Huber c=0.05", err_huber, info_h.success),
        ("Cauchy c=0.05", err_cauchy, info_c.success),
    ]:
        extra = "" if ok is None else f"  ({np.mean(ok):.0%} converged)"
        print(f"    {name:14s} {np.median(e):7.3f} / {e.max():7.3f}{extra}")
    summary.update(outlier_closed_median_deg=np.median(err_closed))
    summary.update(outlier_huber_max_deg=err_huber.max(), outlier_cauchy_max_deg=err_cauchy.max())

    # Error against the closed form after each re-centring (one inner LM solve each,
    # without the final Gauss-Newton polish; ``final`` is the full fit from 179 degrees).
    step = jax.jit(lambda P, Q, R, t: fit_rigid(P, Q, R, t, max_outer=1, polish=0))
    R = rotate_about_axis(rng, clean["R"], 179.0)
    t = clean["Q"].mean(1) - np.einsum("bij,bj->bi", R, clean["P"].mean(1))
    _, R_closed, _ = so3.umeyama(clean["Q"], clean["P"], with_scale=False)
    history = [_angle_deg(R, R_closed)]
    for _ in range(8):
        R, t, _ = step(clean["P"], clean["Q"], R, t)
        history.append(_angle_deg(R, R_closed))
    history = np.maximum(np.array(history), 1e-16)

    # --- PnP ---------------------------------------------------------------------------
    m = 30
    pnp = make_pnp_problems(rng, batch, m, noise_px=1.0)
    K = jnp.asarray(pnp["intrinsics"])
    solve_pnp = jax.jit(lambda X, uv, R0, t0: fit_camera_pose(X, uv, pinhole, K, R0, t0))
    print(f"PnP: {batch} pinhole cameras (f = 500 px), {m} points each, 1 px noise")
    for start in (90.0, 179.0):
        R0, t0 = start_about_centroid(rng, pnp["X"], pnp["R"], pnp["t"], start)
        (R, t, info), seconds = _timed(solve_pnp, pnp["X"], pnp["uv"], R0, t0)
        e = _angle_deg(R, pnp["R"])
        ok = np.asarray(info.success)
        wrong = ok & (e > 5)
        summary[f"pnp_{start:.0f}_success"] = ok.mean()
        print(
            f"  start {start:5.1f} deg (about the cloud's centre): {ok.mean():.0%} succeeded, "
            f"{wrong.sum()} wrong successes, error to truth median {np.median(e[ok]):.3f} deg, "
            f"{seconds:.2f} s"
        )
    R0, _ = start_about_centroid(rng, pnp["X"], pnp["R"], pnp["t"], 179.0)
    c = pnp["X"].mean(1)
    t0 = -(np.einsum("bij,bj->bi", pnp["R"], c) + pnp["t"]) - np.einsum("bij,bj->bi", R0, c)
    R, t, info = solve_pnp(pnp["X"], pnp["uv"], R0, t0)
    ok = np.asarray(info.success)
    e = _angle_deg(R, pnp["R"])
    summary["pnp_behind_wrong_success"] = int((ok & (e > 5)).sum())
    good = f", all within {e[ok].max():.2f} deg of the truth" if ok.any() else ""
    print(
        f"  all points behind the camera at the start: {ok.sum()} succeeded{good}, "
        f"{(~ok).sum()} reported failed"
    )

    # --- Real data: BAL ----------------------------------------------------------------
    path = _bal_path()
    if path is None:
        print("BAL: gtsam is not installed, skipping the real-data demo (pip install gtsam)")
    else:
        bal = load_bal(path)
        problems = bal_pose_problems(bal)
        n_cam = len(problems["R"])
        print(
            f"BAL {os.path.basename(path)}: {n_cam} cameras, {len(bal['points'])} points, "
            f"{len(bal['uv'])} observations; each pose refitted from a start 60 deg away"
        )
        R0, t0 = start_about_centroid(rng, problems["X"], problems["R"], problems["t"], 60.0)
        R, t, info = jax.jit(fit_bal_cameras)(problems, R0, t0)
        e = _angle_deg(R, problems["R"])
        for c in range(n_cam):
            k = int(problems["weights"][c].sum())
            print(
                f"  camera {c}: {k} observations, {'ok' if info.success[c] else 'FAILED'}, "
                f"{e[c]:.3f} deg from the file's pose, rms reprojection "
                f"{np.sqrt(float(info.cost[c]) / k):.2f} px"
            )
        summary["bal_max_deg"] = e.max()

    # --- Plot --------------------------------------------------------------------------
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ax = axes[0]
    it = np.arange(len(history))
    ax.semilogy(it, np.median(history, axis=1), "o-", label="median")
    ax.semilogy(it, history.max(axis=1), "s--", label="max")
    final = np.maximum(final, 1e-16)
    ax.semilogy([it[-1] + 1] * 2, [np.median(final), final.max()], "k*", ms=10)
    ax.annotate(
        "fit_rigid\n(+ Gauss-Newton polish)",
        (it[-1] + 1, final.max()),
        fontsize=8,
        xytext=(-95, 25),
        textcoords="offset points",
    )
    ax.set_xlabel("re-centrings (inner Levenberg-Marquardt solves of <= 3 steps)")
    ax.set_ylabel("angle to the closed form (deg)")
    ax.set_title(f"3D-3D from 179 deg, {batch} problems")
    ax.legend()
    ax = axes[1]
    bins = np.logspace(-3, 2, 40)
    for name, e in [("closed form", err_closed), ("Huber", err_huber), ("Cauchy", err_cauchy)]:
        ax.hist(np.maximum(e, 1e-3), bins=bins, histtype="step", label=name)
    ax.set_xscale("log")
    ax.set_xlabel("rotation error to the truth (deg)")
    ax.set_ylabel("problems")
    ax.set_title("20% gross outliers")
    ax.legend()
    fig.tight_layout()
    out = os.path.join(os.path.dirname(os.path.abspath(__file__)), "figures", "pose_fitting.png")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    fig.savefig(out, dpi=100)
    print(f"wrote {out}")
    return summary


def partial_fit(**kwargs) -> Callable:
    """``fit_rigid`` with keyword options fixed (for ``jax.jit``)."""

    def fit(P, Q, R0=None, t0=None):
        return fit_rigid(P, Q, R0, t0, **kwargs)

    return fit


if __name__ == "__main__":
    start = time.perf_counter()
    main()
    print(f"total {time.perf_counter() - start:.1f} s")
