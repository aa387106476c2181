r"""Closed-form camera pose from 2D-3D matches (PnP) without an initial guess.

The object-space error of SQPnP (Terzakis and Lourakis, "A Consistently Fast and
Globally Optimal Solution to the Perspective-n-Point Problem", ECCV 2020): with the
bearing b_i = (x_i, y_i, 1) of a point in normalised image coordinates and
P_i = I - b_i b_i^T / |b_i|^2 the projector onto the plane orthogonal to it,

    E(R, t) = sum_i w_i |P_i (R X_i + t)|^2

is quadratic in (r, t), r = vec(R) (row-major). The optimal t for a given r is
t(r) = -Q^{-1} B r, Q = sum_i w_i P_i, B = sum_i w_i P_i A_i (A_i r = R X_i), and what is
left is r^T Omega r with Omega = sum_i w_i (P_i (A_i - Q^{-1} B))^T (P_i (A_i - Q^{-1} B)),
a sum of positive semidefinite terms (no cancellation). The world points are centred
on their weighted mean and scaled to unit RMS radius first (t is mapped back after).

r^T Omega r is minimised over SO(3) as SQPnP does: from the nearest rotations to
+-sqrt(3) e_k for the eigenvectors e_k of Omega, here all nine at once, each refined by
Gauss-Newton steps on the manifold (the tangent-space Hessian 2 J^T Omega J is that of
SQPnP's SQP step) with a Levenberg damping that only accepts descent. Of the refined
candidates the one of lowest error that puts most of the (weighted) points in front of
the camera (z > 0) wins, then one Newton step with the exact Riemannian Hessian polishes
it. That step is taken from a constant point, so that the derivative of the result
is the implicit-function one of the minimiser (eigenvectors are never differentiated).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

import so3jax as so3

from .._solvers.checks import batch_shape, check_same_count, check_trailing, work_dtype
from .._typing import Float

# Gauss-Newton steps per start. Noise-free problems converge quadratically; with noise
# the steps contract linearly by about the residual over the curvature, and one exact
# Newton step polishes the winner (a second one changes R by < 1e-13 rad for n >= 6).
_SEARCH_STEPS = 15
# Eigenvectors of Omega (smallest eigenvalues first) whose projections start the search.
_STARTS = 9


def _mv(omega: Array, r: Array) -> Array:
    """Omega r for the rows of r (k, 9) (Omega is symmetric)."""
    return r @ omega


def _tangents(R: Array) -> Array:
    """J (..., 3, 9): row k is vec(hat(e_k) R), the derivative of exp(d) R along d_k."""
    r0, r1, r2 = R[..., 0, :], R[..., 1, :], R[..., 2, :]
    z = jnp.zeros_like(r0)
    rows = [(z, -r2, r1), (r2, z, -r0), (-r1, r0, z)]
    return jnp.stack([jnp.concatenate(row, axis=-1) for row in rows], axis=-2)


def _solve3(A: Array, b: Array) -> Array:
    """A^{-1} b for a symmetric positive definite 3x3 A by the adjugate; 0 if det <= 0."""
    a00, a01, a02 = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    a11, a12, a22 = A[..., 1, 1], A[..., 1, 2], A[..., 2, 2]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    x = jnp.stack(
        [c00 * b0 + c01 * b1 + c02 * b2, c01 * b0 + c11 * b1 + c12 * b2,
         c02 * b0 + c12 * b1 + c22 * b2], axis=-1,
    )  # fmt: skip
    ok = det > 0
    return jnp.where(ok[..., None], x / jnp.where(ok, det, 1)[..., None], 0)


def _positive_definite(A: Array) -> Array:
    """Sylvester's criterion on a symmetric 3x3 A, with a margin relative to its trace."""
    margin = 64 * jnp.finfo(A.dtype).eps * jnp.trace(A, axis1=-2, axis2=-1)
    a00, a01, a02 = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    a11, a12, a22 = A[..., 1, 1], A[..., 1, 2], A[..., 2, 2]
    m2 = a00 * a11 - a01 * a01
    det = (
        a00 * (a11 * a22 - a12 * a12)
        - a01 * (a01 * a22 - a12 * a02)
        + a02 * (a01 * a12 - a11 * a02)
    )
    return (a00 > margin) & (m2 > margin * a00) & (det > margin * m2)


def _hessians(R: Array, y: Array, omega: Array) -> tuple[Array, Array, Array]:
    """(gradient, Gauss-Newton Hessian, exact Hessian) of r^T Omega r at the rotations
    R (k, 3, 3), y = Omega r (k, 9), in the coordinates d of exp(d) R. The exact Hessian
    adds the second-order term of exp: tr((E_k E_l + E_l E_k) R Y^T) = C_kl + C_lk -
    2 tr(C) delta_kl, C = R Y^T, Y = mat(y)."""
    k = R.shape[0]
    J = _tangents(R)
    grad = 2 * jnp.sum(J * y[:, None, :], axis=-1)
    # One (3 k, 9) x (9, 9) product per problem: a dot is faster here than a fused sum.
    omega_J = (J.reshape(3 * k, 9) @ omega).reshape(k, 3, 9)
    gn = 2 * jnp.sum(J[:, :, None, :] * omega_J[:, None, :, :], axis=-1)
    C = R @ jnp.swapaxes(y.reshape(k, 3, 3), -1, -2)
    eye = jnp.eye(3, dtype=R.dtype)
    trace = jnp.trace(C, axis1=-2, axis2=-1)[:, None, None]
    exact = gn + C + jnp.swapaxes(C, -1, -2) - 2 * trace * eye[None]
    return grad, gn, exact


def _flat(R: Array) -> Array:
    return R.reshape(R.shape[:-2] + (9,))


def _search(R: Array, omega: Array) -> tuple[Array, Array]:
    """Damped Gauss-Newton from every start at once (R: (k, 3, 3)); (R, cost) after it."""
    dtype = R.dtype
    eye = jnp.eye(3, dtype=dtype)
    floor = 16 * jnp.finfo(dtype).eps  # Omega has trace 1: an absolute damping floor

    def step(_, state):
        R, y, cost, lam = state
        grad, gn, _ = _hessians(R, y, omega)
        scale = jnp.trace(gn, axis1=-2, axis2=-1) / 3 + floor
        H = gn + (lam * scale + floor)[:, None, None] * eye[None]
        R_new = so3.exp(-_solve3(H, grad)) @ R
        y_new = _mv(omega, _flat(R_new))
        cost_new = jnp.sum(_flat(R_new) * y_new, axis=-1)
        better = cost_new <= cost
        R = jnp.where(better[..., None, None], R_new, R)
        y = jnp.where(better[..., None], y_new, y)
        cost = jnp.where(better, cost_new, cost)
        lam = jnp.clip(jnp.where(better, lam / 8, lam * 8), 1e-9, 1e9).astype(dtype)
        return R, y, cost, lam

    y = _mv(omega, _flat(R))
    cost = jnp.sum(_flat(R) * y, axis=-1)
    lam = jnp.full(R.shape[:-2], 1e-6, dtype)
    R, _, cost, _ = jax.lax.fori_loop(0, _SEARCH_STEPS, step, (R, y, cost, lam))
    return R, cost


def _newton(R: Array, omega: Array) -> Array:
    """One Newton step with the exact Hessian where it is positive definite, else a
    damped Gauss-Newton one (degenerate data)."""
    grad, gn, exact = (x[0] for x in _hessians(R[None], _mv(omega, _flat(R)[None]), omega))
    floor = 16 * jnp.finfo(R.dtype).eps
    damped = gn + (jnp.trace(gn) * 1e-6 + floor) * jnp.eye(3, dtype=R.dtype)
    H = jnp.where(_positive_definite(exact), exact, damped)
    return so3.exp(-_solve3(H, grad)) @ R


def solve_pnp_one(X: Array, xy: Array, w: Array) -> tuple[Array, Array]:
    """``solve_pnp`` of one problem: X (n, 3), xy (n, 2), w (n,) of one floating dtype.

    Unbatched and unchecked, for jitted code that maps it itself (``jax.vmap``).

    Examples:
        >>> X = jnp.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [1, -1, 0.5]])
        >>> P = X @ so3.rx(0.3).T + jnp.array([[0.1, -0.2, 5.0]])
        >>> R, t = fitting._pnp.solve_pnp_one(X, P[:, :2] / P[:, 2:], jnp.ones(6))
        >>> print(jnp.round(t, 4))
        [ 0.1 -0.2  5. ]
    """
    dtype = X.dtype
    n = X.shape[0]
    eye = jnp.eye(3, dtype=dtype)
    used = w > 0
    nan_weight = jnp.any(jnp.isnan(w))
    # Points of weight 0 are replaced by zeros, so that whatever they hold is ignored.
    w = jnp.where(used, w, 0)
    X = jnp.where(used[:, None], X, 0)
    xy = jnp.where(used[:, None], xy, 0)
    total = jnp.sum(w)
    total = jnp.where(total > 0, total, 1)
    centre = (w @ X) / total
    Xc = X - centre[None, :]
    spread = jnp.sum(w * jnp.sum(Xc * Xc, axis=-1)) / total
    scale = jnp.sqrt(jnp.where(spread > 0, spread, 1))
    Xs = Xc / scale

    b = jnp.concatenate([xy, jnp.ones((n, 1), dtype)], axis=-1)
    u = b / jnp.sqrt(jnp.sum(b * b, axis=-1, keepdims=True))
    P = eye[None] - u[:, :, None] * u[:, None, :]
    Q = jnp.einsum("n,nij->ij", w, P)
    # A_i r = R X_i for r = vec(R) row-major: A_i[a, 3 j + k] = delta_aj X_ik.
    A = (eye[None, :, :, None] * Xs[:, None, None, :]).reshape(n, 3, 9)
    B = jnp.einsum("n,nab,nbc->ac", w, P, A)
    # Q is singular only if all bearings agree (or nothing has weight): the ridge keeps its
    # inverse finite. It is eps^2 relative: a ridge of eps would bias the depth (Q's weak
    # direction, about the field of view squared) by far more than eps.
    Q_safe = Q + (jnp.finfo(dtype).eps ** 2 * jnp.trace(Q)) * eye
    T = jax.vmap(lambda col: _solve3(Q_safe, col), in_axes=1, out_axes=1)(B)
    PM = jnp.einsum("nab,nbc->nac", P, A - T[None])
    omega = jnp.einsum("n,nac,nad->cd", w, PM, PM)
    norm = jnp.trace(omega)
    omega = omega / jnp.where(norm > 0, norm, 1)

    # The search picks a basin; only the final Newton step carries derivatives.
    omega_c = jax.lax.stop_gradient(omega)
    _, vectors = jnp.linalg.eigh(omega_c)
    E = math.sqrt(3) * jnp.swapaxes(vectors[:, :_STARTS], 0, 1).reshape(_STARTS, 3, 3)
    starts = so3.project(jnp.concatenate([E, -E], axis=0))
    R, cost = _search(starts, omega_c)

    # Depth of each point for each candidate: row 2 of R X_s + t(r).
    sg = jax.lax.stop_gradient
    depth_t = -jnp.sum(sg(T[2])[None] * _flat(R), axis=-1)
    depth = jnp.sum(R[:, None, 2, :] * sg(Xs)[None], axis=-1) + depth_t[:, None]
    front = jnp.sum(jnp.where(depth > 0, sg(w)[None], 0), axis=-1)
    visible = 2 * front > sg(jnp.sum(w))
    best = jnp.where(
        jnp.any(visible), jnp.argmin(jnp.where(visible, cost, jnp.inf)), jnp.argmin(cost)
    )
    # One exact Newton step from the winner (a constant): quadratic convergence, and the
    # derivative of the minimiser by the implicit function theorem.
    R = _newton(sg(R[best]), omega)

    t = scale * (-T @ R.reshape(9)) - R @ centre
    # NaN anywhere in the points used gives NaN out (the search's argmin would hide it).
    bad = ~jnp.isfinite(jnp.sum(X) + jnp.sum(xy) + total) | nan_weight
    return jnp.where(bad, jnp.nan, R), jnp.where(bad, jnp.nan, t)


# Problems solved together by one vmap: large batches go through a loop over chunks of
# this size, whose working set stays in cache (a whole-batch vmap is memory bound).
_CHUNK = 64


@jax.jit
def _solve_batch(X: Array, xy: Array, w: Array) -> tuple[Array, Array]:
    """solve_pnp_one over a flat batch: X (m, n, 3), xy (m, n, 2), w (m, n)."""
    size = X.shape[0]
    solve = jax.vmap(solve_pnp_one)
    if size <= _CHUNK:
        return solve(X, xy, w)
    # Padded to whole chunks (zeros: finite filler) so that the body compiles once.
    chunks = -(-size // _CHUNK)
    pad = chunks * _CHUNK - size
    flat = tuple(
        jnp.pad(a, [(0, pad)] + [(0, 0)] * (a.ndim - 1)).reshape((chunks, _CHUNK) + a.shape[1:])
        for a in (X, xy, w)
    )
    R, t = jax.lax.map(lambda a: solve(*a), flat)
    return R.reshape(-1, 3, 3)[:size], t.reshape(-1, 3)[:size]


def solve_pnp(
    X: Float[ArrayLike, "*batch n 3"],
    xy: Float[ArrayLike, "*batch n 2"],
    weights: Float[ArrayLike, "*batch n"] | None = None,
) -> tuple[Float[Array, "*batch 3 3"], Float[Array, "*batch 3"]]:
    r"""Camera pose from n >= 4 points without an initial guess (closed-form PnP).

    The global minimiser over (R, t) of SQPnP's object-space error
    sum_i w_i |P_i (R X_i + t)|^2, P_i the projector orthogonal to the bearing
    (x_i, y_i, 1) (Terzakis and Lourakis, ECCV 2020), among the poses that put most of
    the weighted points in front of the camera (z > 0). On noise-free data it is the
    true pose; with noise it is close to the least-squares reprojection fit, and a
    start in the right basin for ``fit_camera_pose``. Planar scenes (4 points or more)
    and general ones (6 or more; 4 and 5 too, whose ambiguity it resolves by the
    error) alike. World to camera: X_cam = R X + t.

    Args:
        X: world points, shape (..., n, 3).
        xy: their normalised image coordinates ((u - cx) / fx, (v - cy) / fy), shape
            (..., n, 2).
        weights: per-point weights >= 0, shape (..., n); default 1. A point of weight 0
            (or less) is ignored, whatever its coordinates (a RANSAC inlier mask).

    Returns:
        (R, t): rotations (..., 3, 3) and translations (..., 3) in the promoted
        floating dtype of X and xy (half precision is computed in float32). Data that
        do not determine the pose (fewer than 4 points of positive weight, collinear
        points) give a finite pose, the best of those found (none at all: the identity
        and t = 0); NaN in a point of positive weight or in a weight gives NaN. The
        derivatives (``jax.jvp``, ``jax.grad``) are those of the minimiser.

    Examples:
        >>> X = jnp.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [1, -1, 0.5]])
        >>> P = X @ so3.ry(0.5).T + jnp.array([[0.2, 0.1, 6.0]])
        >>> R, t = fitting.solve_pnp(X, P[:, :2] / P[:, 2:])
        >>> print(float(so3.distance(R, so3.ry(0.5))) < 1e-4, jnp.round(t, 4))
        True [0.2 0.1 6. ]
    """
    name = "so3jax.fitting.solve_pnp"
    X, xy = jnp.asarray(X), jnp.asarray(xy)
    check_trailing(name, "X", X, ("n", 3))
    check_trailing(name, "xy", xy, ("n", 2))
    check_same_count(name, ("X", X, -2), ("xy", xy, -2))
    out_dtype, dtype = work_dtype(name, X, xy)
    n = X.shape[-2]
    if weights is None:
        w = jnp.ones((n,), dtype)
    else:
        w = jnp.asarray(weights)
        check_trailing(name, "weights", w, (n,))
        w = w.astype(dtype)
    batch = batch_shape(name, [("X", X, 2), ("xy", xy, 2), ("weights", w, 1)])
    # Flattened before the compiled solve: every batch shape of m problems shares it.
    size = math.prod(batch)
    R, t = _solve_batch(
        jnp.broadcast_to(X.astype(dtype), batch + (n, 3)).reshape(size, n, 3),
        jnp.broadcast_to(xy.astype(dtype), batch + (n, 2)).reshape(size, n, 2),
        jnp.broadcast_to(w, batch + (n,)).reshape(size, n),
    )
    return R.reshape(batch + (3, 3)).astype(out_dtype), t.reshape(batch + (3,)).astype(out_dtype)
