r"""Averages of rotations: chordal (L2 in the embedding), geodesic (Karcher) and the
robust geodesic median (L1), all reducing over axis -3 of (..., n, 3, 3).

The iterative averages run a ``lax.while_loop`` on inputs with their gradient
stopped, then take one final step whose derivative is the implicit-function one at
the fixed point (the value is the loop's): forward and reverse mode both work and
cost one linear solve, not a trip back through the iterations.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from ._kabsch import check_samples, prepare_weights
from ._numerics import broadcast_batch, check_batch, eps, prepare, safe_divide, safe_norm
from ._polar import project_raw as _project_raw
from ._skew import cross
from ._so3 import (
    exp_raw,
    log_raw,
    matmul_raw,
    right_jacobian_inverse_raw,
    transpose,
)
from ._typing import Float, Real


def _prepare_samples(fn: str, R: ArrayLike, weights: ArrayLike | None):
    (R,), dtype = prepare(fn, ("R", R, (3, 3)))
    check_samples(fn, "R", R, (3, 3))
    w = prepare_weights(fn, weights, R.shape[-3], R.dtype)
    check_batch(fn, [("R", R, 3), ("weights", w, 1)])
    R, w = broadcast_batch((R, 2), (w, 0))
    return R, w, dtype


def chordal_mean_raw(R: Array, w: Array) -> Array:
    M = jnp.einsum("...n,...nij->...ij", w, R)
    # No data (all weights zero): the identity, with a zero (not NaN) derivative.
    empty = jnp.all(M == 0, axis=(-2, -1))[..., None, None]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=M.dtype), M.shape)
    return jnp.where(empty, eye, _project_raw(jnp.where(empty, eye, M)))


def _residuals(X: Array, R: Array) -> Array:
    """r_i = log(X^T R_i), the samples in the tangent space at X (right/body frame)."""
    return log_raw(matmul_raw(transpose(X)[..., None, :, :], R))


def _left_jacobian_inverse(r: Array) -> Array:
    """J_l^-1(r) = J_r^-1(-r), the shared kernel of so3jax.left_jacobian_inverse."""
    return right_jacobian_inverse_raw(-r)


def _default_tol(x: Array) -> float:
    # eps^0.8: 3e-13 rad in float64, 3e-6 rad in float32, above the rounding floor
    # of a sum of logarithms yet well below any statistical error.
    return eps(x) ** 0.8


def _make_loop(step):
    """A loop X <- X exp(step(X, R, w)) until every |step| < tol or max_iter steps.

    The loop functions are built once, at import, and everything else travels in the
    carry: a fresh closure per call would make each eager call trace and compile the
    loop again.
    """

    def cond(state):
        _, it, size, _, _, tol, max_iter = state
        return (it < max_iter) & jnp.any(size >= tol)

    def body(state):
        X, it, _, R, w, tol, max_iter = state
        d = step(X, R, w)
        size = jnp.sqrt(jnp.sum(d * d, axis=-1))
        return matmul_raw(X, exp_raw(d)), it + 1, size, R, w, tol, max_iter

    def loop(X0: Array, R: Array, w: Array, tol: float, max_iter: int) -> Array:
        size0 = jnp.full(X0.shape[:-2], jnp.inf, dtype=X0.dtype)
        state = (X0, jnp.asarray(0), size0, R, w, jnp.asarray(tol, X0.dtype), jnp.asarray(max_iter))
        return jax.lax.while_loop(cond, body, state)[0]

    return loop


def _solve3(M: Array, v: Array) -> Array:
    """M^-1 v for 3x3 M by Cramer's rule (columns c_k): cheap to compile and to batch.

    x_0 = (c_1 x c_2).v / det, x_1 = (c_2 x c_0).v / det, x_2 = (c_0 x c_1).v / det.
    The matrices solved here (the Gauss-Newton and stationarity Jacobians) are
    well conditioned wherever the average is unique; a singular one gives 0.
    """
    c0, c1, c2 = M[..., :, 0], M[..., :, 1], M[..., :, 2]
    rows = jnp.stack([cross(c1, c2), cross(c2, c0), cross(c0, c1)], axis=-2)
    det = jnp.sum(c0 * rows[..., 0, :], axis=-1)
    # det = 0 only without data (all weights zero): no step, and a zero derivative.
    return safe_divide(jnp.einsum("...ij,...j->...i", rows, v), det[..., None])


def _implicit_step(X: Array, M: Array, F: Array) -> Array:
    r"""X exp(d - d) with d = M^-1 F: the value X, the derivative X [M^-1 dF]x.

    At a fixed point F(X, R_i, w_i) = 0 with dF/d(step) = M, this is the exact first
    derivative of the solution (implicit function theorem).
    """
    d = _solve3(M, F)
    return matmul_raw(X, exp_raw(d - jax.lax.stop_gradient(d)))


def _gauss_newton_step(X: Array, R: Array, w: Array) -> Array:
    # Residuals r_i(d) = log(exp(-d) X^T R_i) ≈ r_i - J_l^-1(r_i) d; the normal
    # equations use J^T r = r (J_l^-1(r)^T r = r).
    r = _residuals(X, R)
    J = _left_jacobian_inverse(r)
    N = jnp.einsum("...n,...nki,...nkj->...ij", w, J, J)
    g = jnp.einsum("...n,...ni->...i", w, r)
    return _solve3(N, g)


_gauss_newton_loop = _make_loop(_gauss_newton_step)


def geodesic_mean_raw(R: Array, w: Array, tol: float, max_iter: int) -> Array:
    R_c, w_c = jax.lax.stop_gradient(R), jax.lax.stop_gradient(w)
    X = _gauss_newton_loop(chordal_mean_raw(R_c, w_c), R_c, w_c, tol, max_iter)
    r = _residuals(X, R)
    F = jnp.einsum("...n,...ni->...i", w, r)
    M = jnp.einsum("...n,...nij->...ij", w_c, _left_jacobian_inverse(jax.lax.stop_gradient(r)))
    return _implicit_step(X, M, F)


def _weiszfeld_parts(X: Array, R: Array, w: Array, near: float):
    """Unit directions and distances to the samples, with the samples at X set apart."""
    r = _residuals(X, R)
    dist_sq = jnp.sum(r * r, axis=-1)
    at_x = dist_sq < near * near
    dist = jnp.sqrt(jnp.where(at_x, 1.0, dist_sq))
    w_away = jnp.where(at_x, 0.0, w)
    u = r / dist[..., None]
    return r, u, dist, at_x, w_away


def _near(x: Array) -> float:
    # Closer than this to a sample, X is taken to be on it (eps^(2/3): 4e-11 rad
    # in float64, 2e-5 rad in float32, above the rounding of log near the identity).
    return eps(x) ** (2.0 / 3.0)


def _median_hessian(w_away: Array, u: Array, dist: Array, r: Array) -> Array:
    """-dF/d(step) for F = sum_i w_i u_i: sum_i w_i (I - u_i u_i^T) J_l^-1(r_i) / |r_i|."""
    outer = u[..., :, None] * u[..., None, :]
    P = jnp.broadcast_to(jnp.eye(3, dtype=u.dtype), outer.shape) - outer
    return jnp.einsum("...n,...nij,...njk->...ik", w_away / dist, P, _left_jacobian_inverse(r))


def _l1_cost(X: Array, R: Array, w: Array) -> Array:
    r = _residuals(X, R)
    return jnp.einsum("...n,...n->...", w, safe_norm(r))


def _median_step(X: Array, R: Array, w: Array) -> Array:
    # Weiszfeld step T among the samples away from X; a sample on X (weight eta)
    # shrinks it by (1 - eta / |pull|)^+ and stops it where X is the median
    # (Vardi and Zhang 2000), so there is never a division by a zero distance.
    r, u, dist, at_x, w_away = _weiszfeld_parts(X, R, w, _near(R))
    pull = jnp.einsum("...n,...ni->...i", w_away, u)
    inv = jnp.sum(w_away / dist, axis=-1)
    T = safe_divide(pull, inv[..., None])
    eta = jnp.sum(jnp.where(at_x, w, 0.0), axis=-1)
    pull_norm = jnp.sqrt(jnp.sum(pull * pull, axis=-1))
    shrink = jnp.maximum(0.0, 1.0 - safe_divide(eta, pull_norm))
    T = jnp.where(pull_norm == 0, 0.0, shrink)[..., None] * T
    # Weiszfeld crawls near the median: linearly with a ratio near 1 when the median
    # is a sample it approaches, and slowly too when the median is close to one.
    # Two more candidates fix both: the Newton step on sum_i w_i u_i = 0 (quadratic
    # off the samples) and the jump onto the nearest sample (the Vardi-Zhang rule
    # then keeps X there if it is the median). The candidate with the lowest cost is
    # taken, ties going to T, so the descent of the Weiszfeld iteration is kept (a
    # NaN candidate never wins).
    newton = _solve3(_median_hessian(w_away, u, dist, r), pull)
    nearest = jnp.argmin(jnp.where(w_away > 0, dist, jnp.inf), axis=-1)
    pick = jax.nn.one_hot(nearest, r.shape[-2], dtype=r.dtype)
    jump = jnp.einsum("...n,...ni->...i", pick, r)
    jump = jnp.where(jnp.any(w_away > 0, axis=-1)[..., None], jump, 0.0)

    # The three costs in one evaluation over a stacked leading axis.
    candidates = jnp.stack([T, newton, jump])
    cost_T, cost_newton, cost_jump = _l1_cost(matmul_raw(X, exp_raw(candidates)), R, w)
    use_newton = cost_newton < jnp.minimum(cost_T, cost_jump)
    use_jump = ~use_newton & (cost_jump < cost_T)
    return jnp.where(use_newton[..., None], newton, jnp.where(use_jump[..., None], jump, T))


_median_loop = _make_loop(_median_step)


def geodesic_median_raw(R: Array, w: Array, tol: float, max_iter: int) -> Array:
    R_c, w_c = jax.lax.stop_gradient(R), jax.lax.stop_gradient(w)
    X = _median_loop(chordal_mean_raw(R_c, w_c), R_c, w_c, tol, max_iter)

    r, u, dist, at_x, w_away = _weiszfeld_parts(X, R, w, _near(R))
    # Zero-weight samples on X do not hold it there.
    on_sample = jnp.any(at_x & (w > 0), axis=-1)
    # Not on a sample: F = sum w_i u_i = 0, dF/d(step) = sum w_i (I - u u^T) J_l^-1(r_i) / |r_i|.
    F = jnp.einsum("...n,...ni->...i", w_away, u)
    M = _median_hessian(*(jax.lax.stop_gradient(x) for x in (w_away, u, dist, r)))
    M = jnp.where(
        on_sample[..., None, None], jnp.broadcast_to(jnp.eye(3, dtype=M.dtype), M.shape), M
    )
    free = _implicit_step(X, M, jnp.where(on_sample[..., None], 0.0, F))
    # On a sample: the median is that sample and moves with it (several coincident
    # samples: their weighted tangent average).
    w_on = jnp.where(at_x, w, 0.0)
    eta = jnp.sum(w_on, axis=-1)
    r_on = safe_divide(jnp.einsum("...n,...ni->...i", w_on, r), eta[..., None])
    snapped = matmul_raw(X, exp_raw(jnp.where(on_sample[..., None], r_on, 0.0)))
    return jnp.where(on_sample[..., None, None], snapped, free)


# ---------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------


def chordal_mean(
    R: Real[ArrayLike, "*#batch n 3 3"], weights: Real[ArrayLike, "*#batch n"] | None = None
) -> Float[Array, "*#batch 3 3"]:
    r"""Chordal L2 mean: argmin over SO(3) of sum_i w_i |R - R_i|_F^2.

    Closed form: the nearest rotation to M = sum_i w_i R_i (``project``: SVD with the
    determinant fixed). Since |R(p) - R(q)|_F^2 = 8 (1 - (p.q)^2) for unit quaternions,
    this equals the quaternion eigenvector mean of Markley et al. 2007 (scipy's
    ``Rotation.mean``). Derivatives are finite wherever the mean is unique
    (s_2 + det s_3 > 0 for the singular values of M). All weights zero: the identity.

    Args:
        R: rotation matrices, shape (..., n, 3, 3); the mean is over axis -3.
        weights: non-negative weights, shape (..., n), default all ones.

    Returns:
        Rotation matrices, shape (..., 3, 3).

    References:
        Hartley, Trumpf, Dai, Li 2013, "Rotation averaging", IJCV 103, Sec. 5.3;
        Markley, Cheng, Crassidis, Oshman 2007, "Averaging quaternions", JGCD 30(4).

    Examples:
        >>> R = jnp.stack([so3.rz(0.1), so3.rz(0.3)])
        >>> print(so3.log(so3.chordal_mean(R)).round(4))
        [0.  0.  0.2]
    """
    R, w, dtype = _prepare_samples("chordal_mean", R, weights)
    return chordal_mean_raw(R, w).astype(dtype)


def geodesic_mean(
    R: Real[ArrayLike, "*#batch n 3 3"],
    weights: Real[ArrayLike, "*#batch n"] | None = None,
    *,
    tol: float | None = None,
    max_iter: int = 50,
) -> Float[Array, "*#batch 3 3"]:
    r"""Geodesic (Karcher, Fréchet L2) mean: argmin over SO(3) of sum_i w_i d(R, R_i)^2.

    Stationarity: sum_i w_i log(R^T R_i) = 0. Riemannian Gauss-Newton from the chordal
    mean: with r_i = log(R^T R_i) and J_i = J_l^-1(r_i),
    d = (sum_i w_i J_i^T J_i)^-1 sum_i w_i r_i, R <- R exp(d), in a ``lax.while_loop``
    until every |d| < tol or ``max_iter`` steps (about 10 for a spread of 0.3 rad in
    float64). The mean is unique for samples within a geodesic ball of radius pi/2
    (Hartley et al. 2013); outside that the iteration finds a local minimiser. The
    derivative is the implicit one at the result, exact to first order at a
    converged stationary point: (sum_i w_i J_l^-1(r_i))^-1 sum_i d(w_i r_i).
    All weights zero: the identity.

    Args:
        R: rotation matrices, shape (..., n, 3, 3); the mean is over axis -3.
        weights: non-negative weights, shape (..., n), default all ones.
        tol: stopping threshold on the step, radians; default eps^0.8 of the dtype
            (3e-13 float64, 3e-6 float32).
        max_iter: iteration cap.

    Returns:
        Rotation matrices, shape (..., 3, 3).

    References:
        Hartley, Trumpf, Dai, Li 2013, "Rotation averaging", IJCV 103, Sec. 5.1
        (Algorithm 1); Manton 2004, "A globally convergent numerical algorithm for
        computing the centre of mass on compact Lie groups", ICARCV.

    Examples:
        >>> R = jnp.stack([so3.rz(0.1), so3.rz(0.4)])
        >>> print(so3.log(so3.geodesic_mean(R, jnp.array([2.0, 1.0]))).round(4))
        [0.  0.  0.2]
    """
    R, w, dtype = _prepare_samples("geodesic_mean", R, weights)
    tol = _default_tol(R) if tol is None else tol
    return geodesic_mean_raw(R, w, tol, max_iter).astype(dtype)


def geodesic_median(
    R: Real[ArrayLike, "*#batch n 3 3"],
    weights: Real[ArrayLike, "*#batch n"] | None = None,
    *,
    tol: float | None = None,
    max_iter: int = 200,
) -> Float[Array, "*#batch 3 3"]:
    r"""Geodesic median (robust L1 mean): argmin over SO(3) of sum_i w_i d(R, R_i).

    Weiszfeld on SO(3) from the chordal mean: with r_i = log(R^T R_i),
    T = (sum_i w_i r_i / |r_i|) / (sum_i w_i / |r_i|), R <- R exp(T). Samples on the
    iterate (|r_i| < eps^(2/3): 4e-11 rad float64, 2e-5 rad float32) are set apart
    by the Vardi-Zhang rule: with their total weight eta and the pull
    p = sum_others w_i r_i / |r_i|, T is scaled by max(0, 1 - eta / |p|), which keeps
    the iterate on a sample that is the median (|p| <= eta) and moves it off one that
    is not; no distance is divided by when zero. Weiszfeld alone crawls when the
    median is on or near a sample, so each step takes whichever of T, the Newton step
    on sum_i w_i r_i / |r_i| = 0 and the jump onto the nearest sample gives the lowest
    cost (ties to T: the cost never increases). The loop stops when every step is
    below ``tol`` or after ``max_iter`` steps (about 35 for 1000 clouds of 20 samples
    spread 0.3 rad, float64).

    A result on a sample is that sample exactly and its derivative follows that
    sample alone; elsewhere the derivative is the implicit one of
    sum_i w_i r_i / |r_i| = 0 (first order). It is undefined where the median is not
    unique (e.g. an even number of samples on one geodesic). All weights zero: the
    identity.

    Args:
        R: rotation matrices, shape (..., n, 3, 3); the median is over axis -3.
        weights: non-negative weights, shape (..., n), default all ones.
        tol: stopping threshold on the step, radians; default eps^0.8 of the dtype.
        max_iter: iteration cap.

    Returns:
        Rotation matrices, shape (..., 3, 3).

    References:
        Hartley, Aftab, Trumpf 2011, "L1 rotation averaging using the Weiszfeld
        algorithm", CVPR (Algorithm 1); Vardi, Zhang 2000, "The multivariate
        L1-median and associated data depth", PNAS 97(4).

    Examples:
        >>> R = jnp.stack([so3.rz(0.1), so3.rz(0.2), so3.rz(2.0)])  # one outlier
        >>> print(so3.log(so3.geodesic_median(R)).round(4))
        [0.  0.  0.2]
    """
    R, w, dtype = _prepare_samples("geodesic_median", R, weights)
    if R.shape[-3] == 0:  # no samples: the identity, as the other means
        return jnp.broadcast_to(jnp.eye(3, dtype=dtype), (*R.shape[:-3], 3, 3))
    tol = _default_tol(R) if tol is None else tol
    return geodesic_median_raw(R, w, tol, max_iter).astype(dtype)
