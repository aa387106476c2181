r"""Least squares on rotations inside optimistix: Gauss-Newton and Levenberg-Marquardt on SO(3).

optimistix updates its unknown by addition, y + step, which a rotation matrix does not
allow. The solvers here are ``optimistix.AbstractLeastSquaresSolver`` s whose unknown
``y`` is any pytree of rotation matrices and ordinary arrays, e.g. a pose ``(R, t)``.
Each step works in the tangent space at the current point: the residual is linearised
as a function of a flat tangent vector delta, through the retraction

    R <- exp(w) R = ``so3jax.lplus(R, w)``  (rotation leaves, w in the world frame),
    x <- x + dx                            (every other leaf),

at delta = 0, where d/dw [exp(w) R p] = -[R p]x = ``so3jax.apply_jacobian(R, p)``
exactly: the linearisation is exact at every iterate, so there is no outer re-centring
loop. optimistix's own descents and searches then act on delta unchanged (they only
ever see tangent vectors): ``LieLevenbergMarquardt`` is ``DampedNewtonDescent`` with a
classical trust region, ``LieGaussNewton`` is ``NewtonDescent`` with step size 1, as in
``optimistix.LevenbergMarquardt`` and ``optimistix.GaussNewton``. The step is taken by
the retraction instead of addition; that is the one change to optimistix's Gauss-Newton
loop (``optimistix/_solver/gauss_newton.py``), which this module follows line by line.

Each linearisation forms the normal equations H = J^T W J, g = J^T W r of the (robust)
cost sum_k rho(|r_k|^2) with the IRLS weights W = rho'(|r_k|^2) frozen (the gradient g
is exact; H is the Gauss-Newton approximation) and solves them by Cholesky: the tangent
is small (6 for a pose), so the dense k x k system is the cheap part. J comes from
``jax.jacfwd`` (or ``jacrev``, ``options={"jac": "bwd"}``) of the residual in the chart,
or from a closed form given as ``normal_equations=`` (used by ``fit_rigid`` and
``fit_camera_pose``).

Stopping rule: a point is converged when its Gauss-Newton step H^-1 g, proposed and not
taken, is below ``atol + rtol * scale`` in ``norm`` (scale 1 for angles, abs(y) for the
other leaves): a gradient test that needs no cost comparison, so that float32 solves
stop cleanly at the rounding level. The trust region compares costs only to accept
steps, and accepts a step whose predicted reduction is itself below the rounding of the
cost (the comparison cannot decide it; the Gauss-Newton model can).

Residual blocks and the robust loss: ``fn`` returns a pytree of arrays; in a leaf of
two or more axes each row along the last axis is one residual block r_k (a 3D point
difference, a 2D reprojection error), in a leaf of at most one axis each entry is one.

Limitations: the tangent is a dense vector (the normal equations are k x k), meant for
poses, rigs and calibrations, not for thousands of unknowns (``so3jax.averaging`` has
its own sparse solver). Differentiating through the solve needs
``adjoint=optimistix.RecursiveCheckpointAdjoint()``: the default implicit adjoint
assumes a Euclidean stationary point.

References:
    Solà, Deray, Atchuthan, "A micro Lie theory for state estimation in robotics",
    arXiv:1812.01537 (2018): retractions and Jacobians on Lie groups.
    Madsen, Nielsen, Tingleff, "Methods for non-linear least squares problems" (2004),
    Sec. 3.2: the initial damping tau * max(diag(J^T J)).
"""

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from equinox import AbstractVar
from jax import Array
from jaxtyping import Bool, Int, PyTree, Scalar

from .._solvers.robust import RobustLoss
from ._chart import normal_equations, retract, tangent_scale, tangent_size
from ._cholesky import DenseCholesky

NormalEquations = Callable[[Any, Any, RobustLoss], tuple[Array, Array, Array]]


def _function_info(half_cost, grad, hess) -> Any:
    operator = lx.MatrixLinearOperator(hess, lx.positive_semidefinite_tag)
    return optx.FunctionInfo.EvalGradHessian(half_cost, grad, operator)


class _TrustRegionState(eqx.Module):
    step_size: Scalar
    growth: Scalar


class _TrustRegion(optx.ClassicalTrustRegion):
    """A trust region for tangent-space steps with Nielsen's damping update.

    The step size is 1 / damping, as in optimistix. With the gain ratio rho = actual /
    predicted reduction (optimistix's quadratic model, ``predict_reduction``), a step
    is accepted if rho > 0 and the damping then shrinks smoothly,
    lambda <- lambda max(1/10, 1 - (2 rho - 1)^3); a rejection multiplies it by
    nu = 2, 4, 8, ... (Madsen, Nielsen and Tingleff 2004, Eq. 2.21, with Marquardt's
    1/10 as the largest reduction instead of 1/3): fewer steps than the classical update,
    which only relaxes the damping when rho > 0.99. The step size
    stays in y's dtype (the stock search makes it float64 under x64, which breaks float32
    solves); the first damping is tau max diag H; and a step whose predicted reduction is
    within rounding of the cost is accepted, since the cost comparison cannot judge it.
    """

    tau: float = 1e-3

    def init(self, y, f_info_struct) -> _TrustRegionState:
        one = jnp.ones((), y.dtype)
        return _TrustRegionState(one, 2 * one)

    def step(self, first_step, y, y_eval, f_info: Any, f_eval_info: Any, state: Any):
        dtype = y.dtype
        predicted = self.predict_reduction(y_eval - y, f_info)
        cost, cost_eval = f_info.as_min(), f_eval_info.as_min()
        change = cost_eval - cost
        # The rounding error of a cost difference: each cost is a sum of many squares.
        rounding = 1024 * jnp.finfo(dtype).eps * jnp.abs(cost) + jnp.finfo(dtype).tiny
        in_rounding = (jnp.abs(predicted) <= rounding) & jnp.isfinite(cost_eval)
        descends = predicted < 0
        rho = jnp.where(descends, change / jnp.where(descends, predicted, -1), 0)
        accept = ((rho > 0) & jnp.isfinite(cost_eval)) | in_rounding | first_step
        relax = jnp.maximum(0.1, 1 - (2 * jnp.where(in_rounding, 1, rho) - 1) ** 3)
        step_size = jnp.where(accept, state.step_size / relax, state.step_size / state.growth)
        growth = jnp.where(accept, 2.0, 2 * state.growth)
        damping = self.tau * jnp.max(jnp.diagonal(f_eval_info.hessian.as_matrix()))
        usable = jnp.isfinite(damping) & (damping > 0)
        initial = jnp.where(usable, 1 / jnp.where(usable, damping, 1), 1)
        step_size = jnp.where(first_step, initial, step_size).astype(dtype)
        growth = jnp.where(first_step, 2.0, growth).astype(dtype)
        return step_size, accept, optx.RESULTS.successful, _TrustRegionState(step_size, growth)


class _LieState(eqx.Module):
    first_step: Bool[Array, ""]
    y_eval: Any
    step: Array  # from y to y_eval, in the scaled coordinates of y
    search_state: Any
    scale: Array  # Jacobi scaling of the tangent at y
    f_info: Any  # optx.FunctionInfo.EvalGradHessian at y, in scaled coordinates
    aux: Any
    descent_state: Any
    newton: Array
    converged: Bool[Array, ""]
    result: optx.RESULTS
    num_accepted_steps: Int[Array, ""]


class AbstractLieGaussNewton(optx.AbstractLeastSquaresSolver):
    """Gauss-Newton-type least squares over rotations and arrays (see the module docstring).

    Subclasses provide ``rtol``, ``atol``, ``norm``, ``descent``, ``search``, ``loss``,
    ``normal_equations`` and ``rotations``. Supports ``options={"jac": "fwd" | "bwd"}``.
    """

    rtol: AbstractVar[float]
    atol: AbstractVar[float]
    norm: AbstractVar[Callable[[PyTree], Scalar]]
    descent: AbstractVar[optx.AbstractDescent]
    search: AbstractVar[optx.AbstractSearch]
    loss: AbstractVar[RobustLoss]
    normal_equations: AbstractVar[NormalEquations | None]
    rotations: AbstractVar[Any]

    def _linearise(self, fn, y, args, options):
        """Cost, gradient and Gauss-Newton Hessian at y in tangent coordinates, and aux."""
        if self.normal_equations is not None:
            _, aux = fn(y, args)  # aux only: XLA drops the unused residual
            return _function_info(*self.normal_equations(y, args, self.loss)), aux
        leaves = jax.tree_util.tree_leaves(y)
        zero = jnp.zeros(tangent_size(y, self.rotations), leaves[0].dtype)

        def chart(delta):
            return fn(retract(y, delta, self.rotations), args)

        if options.get("jac", "fwd") == "bwd":
            jac, _ = jax.jacrev(chart, has_aux=True)(zero)
            residual, aux = chart(zero)
        else:
            residual, linear, aux = jax.linearize(chart, zero, has_aux=True)
            basis = jnp.eye(zero.size, dtype=zero.dtype)
            jac = jax.vmap(linear, out_axes=-1)(basis)
        return _function_info(*normal_equations(residual, jac, self.loss)), aux

    def init(self, fn, y, args, options, f_struct, aux_struct, tags) -> _LieState:
        leaves = jax.tree_util.tree_leaves(y)
        zero = jnp.zeros(tangent_size(y, self.rotations), leaves[0].dtype)
        f_info_struct, _ = eqx.filter_eval_shape(self._linearise, fn, y, args, options)
        f_info = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), f_info_struct)
        return _LieState(
            first_step=jnp.array(True),
            y_eval=y,
            step=zero,
            search_state=self.search.init(zero, f_info_struct),
            scale=jnp.ones_like(zero),
            f_info=f_info,
            aux=jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), aux_struct),
            descent_state=self.descent.init(zero, f_info_struct),
            newton=zero,
            converged=jnp.array(False),
            result=optx.RESULTS.successful,
            num_accepted_steps=jnp.array(0, jnp.int32),
        )

    def step(self, fn, y, args, options, state, tags):
        zero = jnp.zeros_like(state.step)
        f_eval_info, aux_eval = self._linearise(fn, state.y_eval, args, options)
        # Jacobi scaling of the tangent, S = diag(H)^(-1/2): the damping lambda I of the
        # scaled system is Marquardt's lambda diag(H), independent of the units of the
        # unknowns (radians, metres, pixels), and the unpivoted Cholesky sees a
        # well-scaled matrix.
        diagonal = jnp.diagonal(f_eval_info.hessian.as_matrix())
        usable = jnp.isfinite(diagonal) & (diagonal > 0)
        scale_eval = jnp.where(usable, 1 / jnp.sqrt(jnp.where(usable, diagonal, 1)), 1)
        f_eval_info = _function_info(
            f_eval_info.f,
            f_eval_info.grad * scale_eval,
            f_eval_info.hessian.as_matrix() * scale_eval[:, None] * scale_eval[None, :],
        )
        step_size, accept, search_result, search_state = self.search.step(
            state.first_step, zero, state.step, state.f_info, f_eval_info, state.search_state
        )

        def accepted(descent_state):
            descent_state = self.descent.query(zero, f_eval_info, descent_state)
            # The stopping test: the Gauss-Newton step at the new point, not taken.
            newton = lx.linear_solve(
                f_eval_info.hessian, f_eval_info.grad, DenseCholesky(), throw=False
            ).value
            newton = newton * scale_eval
            tolerance = self.atol + self.rtol * tangent_scale(state.y_eval, self.rotations)
            finite_cost = jnp.isfinite(f_eval_info.f)
            solvable = jnp.all(jnp.isfinite(newton))
            converged = self.norm(newton / tolerance) < 1
            result = optx.RESULTS.where(
                finite_cost,
                optx.RESULTS.where(solvable, optx.RESULTS.successful, optx.RESULTS.singular),
                optx.RESULTS.nonfinite,
            )
            kept = (state.y_eval, scale_eval, f_eval_info, aux_eval, descent_state, newton)
            return kept + (converged, result)

        def rejected(descent_state):
            kept = (y, state.scale, state.f_info, state.aux, descent_state, state.newton)
            return kept + (jnp.array(False), optx.RESULTS.successful)

        y, scale, f_info, aux, descent_state, newton, converged, result = jax.lax.cond(
            accept, accepted, rejected, state.descent_state
        )
        delta, descent_result = self.descent.step(step_size, descent_state)
        result = optx.RESULTS.where(
            result == optx.RESULTS.successful,
            optx.RESULTS.where(
                search_result == optx.RESULTS.successful, descent_result, search_result
            ),
            result,
        )
        new_state = _LieState(
            first_step=jnp.array(False),
            y_eval=retract(y, delta * scale, self.rotations),
            step=delta,
            search_state=search_state,
            scale=scale,
            f_info=f_info,
            aux=aux,
            descent_state=descent_state,
            newton=newton,
            converged=converged,
            result=result,
            num_accepted_steps=state.num_accepted_steps + accept.astype(jnp.int32),
        )
        return y, new_state, aux

    def terminate(self, fn, y, args, options, state, tags):
        return state.converged | (state.result != optx.RESULTS.successful), state.result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        # The Gauss-Newton step of the stopping test, computed and not yet taken: taking
        # it costs nothing and leaves y O(rate * tol) from the minimum instead of O(tol).
        done = state.converged & (result == optx.RESULTS.successful)
        final = retract(y, -state.newton, self.rotations)
        y = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), final, y)
        return y, aux, {"num_accepted_steps": state.num_accepted_steps}


class LieGaussNewton(AbstractLieGaussNewton):
    """Gauss-Newton over rotations and arrays: ``optimistix.NewtonDescent``, step size 1.

    Fast and exact near a minimum; from far starts it can overshoot (no step control):
    prefer ``LieLevenbergMarquardt`` unless the start is known to be good.
    """

    rtol: float
    atol: float
    norm: Callable[[PyTree], Scalar]
    descent: optx.NewtonDescent
    search: optx.LearningRate
    loss: RobustLoss
    normal_equations: NormalEquations | None = eqx.field(static=True)
    rotations: Any = eqx.field(static=True)

    def __init__(
        self,
        rtol: float,
        atol: float,
        norm: Callable[[PyTree], Scalar] = optx.max_norm,
        *,
        loss: RobustLoss = RobustLoss(),
        normal_equations: NormalEquations | None = None,
        rotations: Any = None,
    ):
        self.rtol, self.atol, self.norm = rtol, atol, norm
        self.descent = optx.NewtonDescent(linear_solver=DenseCholesky())
        self.search = optx.LearningRate(1.0)
        self.loss, self.normal_equations, self.rotations = loss, normal_equations, rotations


class LieLevenbergMarquardt(AbstractLieGaussNewton):
    """Levenberg-Marquardt over rotations and arrays.

    ``optimistix.DampedNewtonDescent`` (solves (H + lambda I) delta = -g by Cholesky,
    lambda = 1 / step size) with a classical trust region whose first damping is
    ``tau`` max diag H.

    Args:
        rtol, atol: stopping tolerances on the Gauss-Newton step (module docstring).
        norm: norm of the scaled step in the stopping test (default: max norm).
        loss: robust loss on the residual blocks (default: least squares).
        normal_equations: optional closed form of the linearisation,
            ``normal_equations(y, args, loss) -> (0.5 cost, g, H)`` in the tangent
            coordinates at y (as in ``retract``), e.g. ``normal_equations(*jac(y, args),
            loss)`` from a closed-form Jacobian; ``fn`` then only gives the aux output.
            Default: ``jax.jacfwd`` of ``fn`` through ``retract``. It must be hashable
            (a module-level function, or a method of an ``equinox.Module``).
        rotations: which leaves of y are rotations (see ``retract``).
        tau: initial damping relative to the largest diagonal entry of J^T J.
    """

    rtol: float
    atol: float
    norm: Callable[[PyTree], Scalar]
    descent: optx.DampedNewtonDescent
    search: _TrustRegion
    loss: RobustLoss
    normal_equations: NormalEquations | None = eqx.field(static=True)
    rotations: Any = eqx.field(static=True)

    def __init__(
        self,
        rtol: float,
        atol: float,
        norm: Callable[[PyTree], Scalar] = optx.max_norm,
        *,
        loss: RobustLoss = RobustLoss(),
        normal_equations: NormalEquations | None = None,
        rotations: Any = None,
        tau: float = 1e-3,
    ):
        self.rtol, self.atol, self.norm = rtol, atol, norm
        self.descent = optx.DampedNewtonDescent(linear_solver=DenseCholesky())
        self.search = _TrustRegion(tau=tau)
        self.loss, self.normal_equations, self.rotations = loss, normal_equations, rotations
