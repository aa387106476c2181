r"""Pose fitting: rigid 3D-3D alignment and camera pose (PnP), batched.

Both minimise a robust cost sum_i rho(w_i |r_i|^2) over a pose (R, t) with
``LieLevenbergMarquardt`` (or ``LieGaussNewton``) in one ``optimistix.least_squares``
call per problem; a batch is one ``jax.vmap`` of that call, in which every problem
stops on its own test (a finished problem's state is frozen while the others go on).
The entry points are compiled once, at module level: a second call with the same
shapes, dtypes and options, eager or not, reuses the compiled solver.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jax import Array
from jax.typing import ArrayLike

import so3jax as so3

from .._solvers.checks import (
    as_rotation,
    batch_shape,
    check_same_count,
    check_trailing,
    work_dtype,
)
from .._solvers.results import RESULTS
from .._solvers.robust import RobustLoss
from ._lie import LieGaussNewton, LieLevenbergMarquardt
from ._options import FitOptions
from ._pnp import KEPT, solve_pnp_with_alternatives
from ._residuals import (
    Reprojection,
    default_in_front,
    normalised_coordinates,
    pinhole,
    rigid_normal_equations,
    rigid_residuals,
)
from ._status import PoseFit, collinear, outcome, robust_cost


def default_tolerance(dtype) -> float:
    """Stopping tolerance of the Gauss-Newton step: 1e-10 (float64), 1e-5 (float32)."""
    return 1e-10 if jnp.dtype(dtype) == jnp.float64 else 1e-5


def _solver(options: FitOptions, dtype, normal_equations: Callable):
    rtol = default_tolerance(dtype) if options.rtol is None else options.rtol
    atol = default_tolerance(dtype) if options.atol is None else options.atol
    loss = RobustLoss(options.loss, jnp.asarray(options.loss_scale, dtype))
    kind = LieLevenbergMarquardt if options.solver == "levenberg_marquardt" else LieGaussNewton
    return kind(rtol, atol, loss=loss, normal_equations=normal_equations)


def _start(R0: Array | None) -> tuple[Array, Array | None]:
    """(whether R0 is a rotation, the nearest rotation to R0): the solve starts from the
    projection, so that its iterates, retracted on the left, stay rotations."""
    if R0 is None:
        return jnp.array(True), None
    return as_rotation(R0)


def _map_problems(one: Callable, arrays: list[tuple[Array | None, int]]) -> PoseFit:
    """``one`` over the broadcast batch axes of its arguments (given with their number of
    core axes; None stays None): one ``jax.vmap`` over the flattened batch."""
    present = [(x, k) for x, k in arrays if x is not None]
    batch = jnp.broadcast_shapes(*(x.shape[: x.ndim - k] for x, k in present))
    size = math.prod(batch)  # not -1: ambiguous when an axis is empty
    flat = [
        None
        if x is None
        else jnp.broadcast_to(x, batch + x.shape[x.ndim - k :]).reshape(
            (size,) + x.shape[x.ndim - k :]
        )
        for x, k in arrays
    ]
    if batch == ():
        return one(*(None if x is None else x[0] for x in flat))
    axes = [None if x is None else 0 for x in flat]
    out = jax.vmap(one, in_axes=axes)(*flat)
    return jax.tree_util.tree_map(lambda x: x.reshape(batch + x.shape[1:]), out)


@eqx.filter_jit
def _fit_rigid(P, Q, R0, t0, weights, options: FitOptions) -> PoseFit:
    dtype = P.dtype
    solver = _solver(options, dtype, rigid_normal_equations)

    def one(P, Q, R0, t0, weights):
        weights = jnp.ones(P.shape[0], dtype) if weights is None else weights
        start_ok, R0 = _start(R0)
        # The weighted least-squares optimum (Kabsch/Umeyama): the default start, and
        # the pose that a converged fit from another start must not cost more than.
        _, R_known, _ = so3.umeyama(Q, P, weights=weights, with_scale=False)
        R0 = R_known if R0 is None else R0
        if t0 is None:
            t0 = _rigid_translation(P, Q, R0, weights)
        args = (P, Q, weights)
        sol = optx.least_squares(
            rigid_residuals, solver, (R0, t0), args, max_steps=options.max_steps, throw=False
        )
        return outcome(
            sol,
            start_ok=start_ok,
            determined=~collinear(P, weights) & ~collinear(Q, weights),
            geometric=lambda R, t: jnp.array(True),
            cost=robust_cost(rigid_residuals, args, solver.loss),
            known_pose=(R_known, _rigid_translation(P, Q, R_known, weights)),
            alternatives=None,
            residual=lambda y: rigid_residuals(y, args),
            weights=weights,
            noise=options.noise,
            max_rotation_error=options.max_rotation_error,
            normal_equations=lambda y: rigid_normal_equations(y, args, solver.loss),
            scale=jnp.max(jnp.abs(Q), initial=0),
        )

    return _map_problems(one, [(P, 2), (Q, 2), (R0, 2), (t0, 1), (weights, 1)])


def _rigid_translation(P: Array, Q: Array, R: Array, weights: Array) -> Array:
    """The optimal translation for R: mean_w(Q) - R mean_w(P)."""
    total = jnp.maximum(jnp.sum(weights), jnp.finfo(P.dtype).tiny)
    return (weights @ Q - so3.apply(R, weights @ P)) / total


def _prepare_pose(name: str, dtype, n: int, R0, t0, weights):
    """Check and cast the optional start and weights (None stays None)."""
    if R0 is not None:
        R0 = jnp.asarray(R0)
        check_trailing(name, "R0", R0, (3, 3))
        R0 = R0.astype(dtype)
    if t0 is not None:
        t0 = jnp.asarray(t0)
        check_trailing(name, "t0", t0, (3,))
        t0 = t0.astype(dtype)
    if weights is not None:
        weights = jnp.asarray(weights)
        check_trailing(name, "weights", weights, (n,))
        weights = weights.astype(dtype)
    return R0, t0, weights


def _check_batch(name: str, named: list[tuple[str, Array | None, int]]) -> tuple[int, ...]:
    return batch_shape(name, [(a, x, k) for a, x, k in named if x is not None])


def _without_points(batch: tuple[int, ...], R0, t0, dtype) -> PoseFit:
    """n = 0: nothing to solve; the start (projected) or the identity, ``underdetermined``."""
    R = so3.identity(dtype=dtype) if R0 is None else as_rotation(R0)[1]
    t = jnp.zeros(3, dtype) if t0 is None else t0
    result = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, batch), RESULTS.underdetermined)
    return PoseFit(
        jnp.broadcast_to(R, batch + (3, 3)),
        jnp.broadcast_to(t, batch + (3,)),
        result,
        jnp.zeros(batch, bool),
        jnp.zeros(batch, int),
        jnp.zeros(batch, dtype),
        jnp.full(batch, jnp.inf, dtype),
    )


def _cast(fit: PoseFit, dtype) -> PoseFit:
    return PoseFit(
        fit.R.astype(dtype),
        fit.t.astype(dtype),
        fit.result,
        fit.converged,
        fit.steps,
        fit.cost.astype(dtype),
        fit.rotation_error.astype(dtype),
    )


def fit_rigid(
    P: ArrayLike,
    Q: ArrayLike,
    R0: ArrayLike | None = None,
    t0: ArrayLike | None = None,
    *,
    weights: ArrayLike | None = None,
    options: FitOptions = FitOptions(),
) -> PoseFit:
    r"""Rigid 3D-3D alignment: argmin over (R, t) of sum_i rho(w_i |R p_i + t - q_i|^2).

    With ``loss=None`` this is the least-squares problem that Kabsch/Umeyama solve in
    closed form, and the default start is that closed form; robust losses (Huber,
    Cauchy, ...) discount outliers. Levenberg-Marquardt on SO(3) x R^3
    (``LieLevenbergMarquardt``), with each point's Jacobian [apply_jacobian(R, p_i), I]
    in closed form. A fit from a given start that converges to a higher cost than the
    closed form is a ``local_minimum``; with ``FitOptions.noise`` given, one whose
    robust RMS residual exceeds 3 times it is ``residual_too_large``.

    Args:
        P: source points, shape (..., n, 3).
        Q: target points, shape (..., n, 3): the same n (batch axes broadcast).
        R0: initial rotation, shape (..., 3, 3); default: the weighted closed form. A
            matrix is replaced by the nearest rotation (``so3jax.project``); one more
            than 1e-3 from a rotation (max abs(R^T R - I), abs(det R - 1)) makes the
            problem ``invalid_start``.
        t0: initial translation, shape (..., 3); default: the optimal one for R0,
            mean_w(Q) - R0 mean_w(P).
        weights: per-point weights >= 0, shape (..., n): they multiply the squared
            residual before the loss (an information weight); 0 masks a point. Default 1.
        options: a ``FitOptions``.

    Returns:
        A ``PoseFit`` (R, t in the dtype of P; half precision is computed in float32).
        Fewer than 3 points of positive weight (n = 0 included), or points whose spread
        off their principal line is within 16 eps of the cloud's extent (collinear, in P
        or in Q), leave the rotation about that line free: ``underdetermined``, never
        a success, whatever the solver did.

    Examples:
        >>> P = jnp.array([[1.0, 0, 0], [0, 2, 0], [0, 0, 3], [1, 1, 1]])
        >>> R = so3.rz(0.5)
        >>> fit = fitting.fit_rigid(P, P @ R.T + jnp.array([[0.1, 0.2, 0.3]]))
        >>> print(bool(fit.success), bool(jnp.allclose(fit.R, R, atol=1e-6)))
        True True
    """
    name = "fit_rigid"
    P, Q = jnp.asarray(P), jnp.asarray(Q)
    check_trailing(name, "P", P, ("n", 3))
    check_trailing(name, "Q", Q, ("n", 3))
    check_same_count(name, ("P", P, -2), ("Q", Q, -2))
    out_dtype, dtype = work_dtype(name, P, Q)
    R0, t0, weights = _prepare_pose(name, dtype, P.shape[-2], R0, t0, weights)
    batch = _check_batch(
        name, [("P", P, 2), ("Q", Q, 2), ("R0", R0, 2), ("t0", t0, 1), ("weights", weights, 1)]
    )
    if P.shape[-2] == 0:
        return _cast(_without_points(batch, R0, t0, dtype), out_dtype)
    fit = _fit_rigid(P.astype(dtype), Q.astype(dtype), R0, t0, weights, options)
    return _cast(fit, out_dtype)


def _centroid_start(X: Array, R0: Array) -> Array:
    """The translation that puts the centroid of X on the optical axis, 3 rms radii in
    front of the camera (+z), seen from R0."""
    count = max(X.shape[0], 1)  # no points: t0 = 0, not NaN
    centroid = jnp.sum(X, axis=0) / count
    radius = jnp.sqrt(jnp.sum((X - centroid[None, :]) ** 2) / count)
    return jnp.stack([0 * radius, 0 * radius, 3 * radius]) - so3.apply(R0, centroid)


def _uncertified(R0: Array, t0: Array) -> tuple[tuple[Array, Array], tuple[Array, Array]]:
    """The start in place of the closed form and its alternatives (same shapes): a fit
    from it never ends above it, so it certifies nothing and flags nothing."""
    return (R0, t0), (jnp.broadcast_to(R0, (KEPT, 3, 3)), jnp.broadcast_to(t0, (KEPT, 3)))


@eqx.filter_jit
def fit_camera_prepared(
    X, uv, project, camera, R0, t0, weights, in_front, options: FitOptions, certify=None
) -> PoseFit:
    """``fit_camera_pose`` on checked inputs of one dtype (the camera too).

    ``certify``: None (always), or a traced scalar bool, for fits from a given start
    (R0 and t0) whose status matters only when it is true: the closed form, which
    certifies the status and costs more than the fit itself, then runs only on those
    calls (``lax.cond``). RANSAC's local optimisation refits twice and returns the
    second."""
    dtype = X.dtype
    residual = Reprojection(project)
    solver = _solver(options, dtype, residual.normal_equations)

    def one(X, uv, R0, t0, weights):
        weights = jnp.ones(X.shape[0], dtype) if weights is None else weights
        start_ok, R0 = _start(R0)
        if project is pinhole:
            # The globally correct closed form: the default start, and the pose that a
            # converged fit from another start must not cost more than.
            xy = normalised_coordinates(uv, camera)
            if certify is None or R0 is None or t0 is None:
                known, alternatives = solve_pnp_with_alternatives(X, xy, weights)
            else:
                known, alternatives = jax.lax.cond(
                    certify,
                    lambda *_: solve_pnp_with_alternatives(X, xy, weights),
                    _uncertified,
                    R0,
                    t0,
                )
            if R0 is None:
                R0, t0 = known[0], known[1] if t0 is None else t0
        R0 = so3.identity(dtype=dtype) if R0 is None else R0
        t0 = _centroid_start(X, R0) if t0 is None else t0
        if project is not pinhole:
            known = (R0, t0)  # LM never ends above its start: no certificate
            alternatives = None
        args = (X, uv, camera, weights)
        sol = optx.least_squares(
            residual, solver, (R0, t0), args, max_steps=options.max_steps, throw=False
        )

        def visible(R, t):
            return jnp.all(in_front(X @ R.T + t[None, :]) | (weights <= 0))

        return outcome(
            sol,
            start_ok=start_ok,
            determined=(jnp.sum(weights > 0) >= 4) & ~collinear(X, weights),
            geometric=visible,
            cost=robust_cost(residual, args, solver.loss),
            known_pose=known,
            alternatives=alternatives,
            residual=lambda y: residual(y, args),
            weights=weights,
            noise=options.noise,
            max_rotation_error=options.max_rotation_error,
            normal_equations=lambda y: residual.normal_equations(y, args, solver.loss),
            scale=jnp.max(jnp.abs(uv), initial=0),
        )

    return _map_problems(one, [(X, 2), (uv, 2), (R0, 2), (t0, 1), (weights, 1)])


def fit_camera_pose(
    X: ArrayLike,
    uv: ArrayLike,
    project: Callable[[Array, Any], Array] = pinhole,
    camera: Any = None,
    R0: ArrayLike | None = None,
    t0: ArrayLike | None = None,
    *,
    in_front: Callable[[Array], Array] | None = None,
    weights: ArrayLike | None = None,
    options: FitOptions = FitOptions(),
) -> PoseFit:
    r"""Camera pose from 2D-3D matches (PnP): argmin sum_i rho(w_i |pi(R X_i + t) - uv_i|^2).

    X_cam = R X + t (world to camera), pi = ``project(., camera)``. Levenberg-Marquardt
    on SO(3) x R^3 as in ``fit_rigid``; each point's Jacobian is d pi / dP (closed form
    for ``pinhole`` and ``bal_project``, ``jax.jacfwd`` for other models) times
    [apply_jacobian(R, X_i), I]. A problem succeeds only if it converged and every point
    of positive weight ends in front of the camera (``in_front``): a pose that explains
    the image with the scene behind the camera is ``behind_camera``, not a success.
    With ``pinhole``, the closed-form pose (``solve_pnp``) is the default start and a
    certificate: a fit from a given start that converges to a higher cost than the
    closed form is a ``local_minimum``, not a success. With ``FitOptions.noise`` given,
    a fit whose robust RMS residual exceeds 3 times it is ``residual_too_large``.

    Args:
        X: world points, shape (..., n, 3).
        uv: observed image points, shape (..., n, 2).
        project: camera model ``project(P_cam (..., 3), camera) -> (..., 2)``, any
            differentiable pointwise function; default ``pinhole``. It must be hashable
            (a module-level function or an ``equinox.Module``): a new lambda per call
            compiles the solver anew.
        camera: the model's parameters (any pytree of arrays), shared by the batch (for
            per-problem cameras, ``jax.vmap`` this function). ``pinhole``: (fx, fy, cx,
            cy) or None (normalised coordinates); ``bal_project``: (f, k1, k2).
        R0: initial rotation, shape (..., 3, 3). Default: for ``pinhole``, the
            closed-form ``solve_pnp`` (no initial guess needed); for other models the
            identity. A matrix that is not a rotation is replaced by its projection,
            as in ``fit_rigid`` (``invalid_start``).
        t0: initial translation, shape (..., 3). Default: with R0 also omitted and
            ``pinhole``, the closed form's; otherwise the centroid of X on the optical
            axis, 3 rms radii of the cloud in front of the camera (+z, as for
            ``pinhole``; pass t0 for other models).
        in_front: cheirality test on camera-frame points (..., 3) -> (...); default
            ``pinhole_in_front`` for ``pinhole``, ``bal_in_front`` for ``bal_project``,
            none for other models.
        weights: per-point weights >= 0, shape (..., n), as in ``fit_rigid``.
        options: a ``FitOptions`` (``loss_scale`` in the units of uv: pixels).

    Returns:
        A ``PoseFit`` in the dtype of X. Fewer than 4 points of positive weight (n = 0
        included; three points have up to four poses, the P3P ambiguity), or collinear
        world points (as in ``fit_rigid``), do not determine the pose in general:
        ``underdetermined``, never a success.

    Examples:
        >>> X = jnp.array([[0.0, 0, 5], [1, 0, 5], [0, 1, 6], [1, 1, 4], [-1, 0.5, 5]])
        >>> K = jnp.array([500.0, 500, 320, 240])
        >>> R, t = so3.ry(0.1), jnp.array([[0.1, 0.0, 0.2]])
        >>> fit = fitting.fit_camera_pose(X, fitting.pinhole(X @ R.T + t, K), camera=K)
        >>> print(bool(fit.success), bool(jnp.allclose(fit.R, R, atol=1e-4)))
        True True
    """
    name = "fit_camera_pose"
    X, uv = jnp.asarray(X), jnp.asarray(uv)
    check_trailing(name, "X", X, ("n", 3))
    check_trailing(name, "uv", uv, ("n", 2))
    check_same_count(name, ("X", X, -2), ("uv", uv, -2))
    out_dtype, dtype = work_dtype(name, X, uv)
    R0, t0, weights = _prepare_pose(name, dtype, X.shape[-2], R0, t0, weights)
    batch = _check_batch(
        name, [("X", X, 2), ("uv", uv, 2), ("R0", R0, 2), ("t0", t0, 1), ("weights", weights, 1)]
    )
    if X.shape[-2] == 0:
        return _cast(_without_points(batch, R0, t0, dtype), out_dtype)
    if camera is not None:
        camera = jax.tree_util.tree_map(lambda c: jnp.asarray(c).astype(dtype), camera)
    in_front = default_in_front(project) if in_front is None else in_front
    fit = fit_camera_prepared(X.astype(dtype), uv.astype(dtype), project, camera, R0, t0,
                              weights, in_front, options)  # fmt: skip
    return _cast(fit, out_dtype)
