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
+-sqrt(3) e_k for the eigenvectors e_k of Omega, here all nine at once (planar scenes
get eight more, made consistent with the plane: ``_starts_in_plane``), each refined by
a few Gauss-Newton steps on the manifold (the tangent-space Hessian 2 J^T Omega J is that
of SQPnP's SQP step) with a Levenberg damping that only accepts descent. The best
distinct candidates then go on with Newton steps (the exact Riemannian Hessian where it
is positive definite), and of those the one of lowest error that puts most of the
(weighted) points in front of the camera (z > 0) wins; one last Newton step polishes
it. That step is taken from a constant point, so that the derivative of the result
is the implicit-function one of the minimiser (eigenvectors are never differentiated).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

import so3jax as so3

from .._solvers.checks import batch_shape, check_same_count, check_trailing, work_dtype
from .._typing import Float
from ._pnp_search import flat, newton, search, solve3

# Steps per start: _SCREEN_STEPS damped Gauss-Newton ones from every start (a descent
# that holds far from a minimum), then Newton ones for the candidates kept; one more
# Newton step polishes the winner.
_SEARCH_STEPS = 15
# Eigenvectors of Omega (smallest eigenvalues first) whose projections start the search.
_STARTS = 9
# After _SCREEN_STEPS steps from all 2 * _STARTS starts only the KEPT best go on (those
# in front of the camera first, one per basin: a candidate within _SAME_BASIN of a better
# one ranks last). Most starts share a basin; a planar scene has two basins in front
# and their twins behind (equal error: R Rz(pi), -t). With eight kept, against all starts
# run to the end (8,000 noisy problems per kind): the same minimum or a lower one on
# general scenes and planar ones of 8 or more points; a higher one on 2-7 of the planar
# 4-6 point ones.
# Four kept cost a fifth less than eight and, against eight kept and 40 steps (2,000
# problems per kind), end elsewhere as often as eight do (planar 4 points: 5 against 4
# problems; 8 points: 1 and 1; none on general scenes of 4-100 points or planar 6 and
# 20); fit_camera_pose's wrong-success census (10,000 per kind) is unchanged with them.
_SCREEN_STEPS = 3
KEPT = 4
_SAME_BASIN = math.radians(5)
# A scene is planar for the starts when its smallest spread is below this share of its
# total; then the _PLANE_STARTS nearest eigenvectors (+-) also start completed in the plane.
_PLANAR = 1e-2
_PLANE_STARTS = 4


def _screen_rank(R: Array, cost: Array, visible: Array) -> Array:
    """Rank of the screened candidates (lowest first): those in front of the camera by
    their error, then those behind, then those within _SAME_BASIN of a better one."""
    # r^T Omega r <= 3 (Omega has trace 1): + 4 ranks a class after the one before it.
    key = jnp.where(visible, cost, cost + 4)
    order = jnp.arange(key.shape[0])
    # before[a, b]: b ranks before a (ties by index).
    before = (key[None, :] < key[:, None]) | (
        (key[None, :] == key[:, None]) & (order[None, :] < order[:, None])
    )
    # tr(R_a^T R_b) = 1 + 2 cos(angle between them).
    close = jnp.einsum("aij,bij->ab", R, R) > 1 + 2 * math.cos(_SAME_BASIN)
    return jnp.where(jnp.any(before & close, axis=1), key + 8, key)


def _starts_in_plane(E: Array, Xs: Array, w: Array) -> Array:
    """The start matrices E (k, 3, 3) made consistent with a planar scene.

    With the points in a plane of normal m, R X depends on R (I - m m^T) only, so Omega
    has three more null directions (R + v m^T for any v) and its near-null eigenvectors
    mix them in: their projections are arbitrary rotations. Here the normal column is
    rebuilt from the in-plane ones, E m = (E p1) x (E p2) = cof(E) m for in-plane axes
    p1 x p2 = m (scaled alike), which maps the true r (times any alpha) to the true R
    or its twin. The normal is the largest column of adj(S), S the points' scatter
    (exact for rank 2); no eigensolver (a batched LAPACK call more in the solver's
    program can deadlock XLA's CPU runtime)."""
    sg = jax.lax.stop_gradient
    Xs, w = sg(Xs), sg(w)
    S = [[jnp.sum(w * Xs[:, i] * Xs[:, j]) for j in range(3)] for i in range(3)]
    rows = [jnp.stack(row) for row in S]
    adj = jnp.stack([jnp.cross(rows[1], rows[2]), jnp.cross(rows[2], rows[0]),
                     jnp.cross(rows[0], rows[1])])  # fmt: skip
    sizes = jnp.sum(adj * adj, axis=-1)
    normal = adj[jnp.argmax(sizes)]
    normal = normal / jnp.sqrt(jnp.where(sizes.max() > 0, sizes.max(), 1))
    # Smallest spread: det(S) / tr(adj(S)) (the rest's product over their sum).
    det = jnp.sum(rows[0] * adj[0])
    smallest = det / jnp.where(jnp.trace(adj) > 0, jnp.trace(adj), 1)
    planar = smallest < _PLANAR * (S[0][0] + S[1][1] + S[2][2])
    En = jnp.sum(E * normal[None, None, :], axis=-1)  # E m
    in_plane = E - En[:, :, None] * normal[None, None, :]
    e0, e1, e2 = in_plane[:, :, 0], in_plane[:, :, 1], in_plane[:, :, 2]
    cof_m = (normal[0] * jnp.cross(e1, e2) + normal[1] * jnp.cross(e2, e0)
             + normal[2] * jnp.cross(e0, e1))  # fmt: skip
    size = jnp.sum(in_plane * in_plane, axis=(-2, -1))[:, None] / 2
    column = cof_m / jnp.sqrt(jnp.where(size > 0, size, 1))
    completed = in_plane + column[:, :, None] * normal[None, None, :]
    return jnp.where(planar, completed, E)


def _in_camera(R: Array, T: Array, Xs: Array, rows: tuple[int, ...] = (0, 1, 2)) -> list[Array]:
    """Rows of the points in the camera frame, R X_s + t(r), for each rotation R (k, 3, 3):
    one (k, n) array per row asked for (written out: a reduction over an axis of 3 is
    several times slower on the CPU)."""
    sg = jax.lax.stop_gradient
    T, Xs = sg(T), sg(Xs)
    r = flat(R)
    out = []
    for a in rows:
        t_a = -jnp.sum(T[a][None] * r, axis=-1)
        out.append(sum(R[:, a, j, None] * Xs[None, :, j] for j in range(3)) + t_a[:, None])
    return out


def _visible(depth: Array, w: Array) -> Array:
    """Whether most of the weight is in front of the camera, per candidate (depth (k, n))."""
    sg = jax.lax.stop_gradient
    front = jnp.sum(jnp.where(depth > 0, sg(w)[None], 0), axis=-1)
    return 2 * front > sg(jnp.sum(w))


def _object_error(points: list[Array], u: Array, w: Array) -> Array:
    """sum_i w_i |P_i p_i|^2 from the residuals themselves (points: rows (k, n)), where
    r^T Omega r cancels: on noise-free data it tells the true pose (error ~ eps^2) from
    a close second minimum (1e-17 in r^T Omega r is rounding)."""
    sg = jax.lax.stop_gradient
    u = sg(u)
    along = sum(p * u[None, :, a] for a, p in enumerate(points))
    rho_sq = sum(jnp.square(p - along * u[None, :, a]) for a, p in enumerate(points))
    return jnp.sum(sg(w)[None] * rho_sq, axis=-1)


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
    return solve_pnp_with_alternatives(X, xy, w)[0]


def solve_pnp_with_alternatives(
    X: Array, xy: Array, w: Array
) -> tuple[tuple[Array, Array], tuple[Array, Array]]:
    """(``solve_pnp_one``'s pose, the KEPT distinct candidates it was chosen from as
    (R (k, 3, 3), t (k, 3)), without derivatives): other local minima of the error, for
    telling whether the data single out one pose (``fitting._status``)."""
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
    # A_i r = R X_i for r = vec(R) row-major: A_i[a, 3 j + k] = delta_aj X_ik, so
    # (P_i A_i)[a, 3 j + k] = P_i[a, j] X_ik, written out (a batched 3 x 3 by 3 x 9 dot
    # is several times slower on the CPU).
    PA = (P[:, :, :, None] * Xs[:, None, None, :]).reshape(n, 3, 9)
    B = jnp.sum(w[:, None, None] * PA, axis=0)
    # Q is singular only if all bearings agree (or nothing has weight): the ridge keeps its
    # inverse finite. It is eps^2 relative: a ridge of eps would bias the depth (Q's weak
    # direction, about the field of view squared) by far more than eps.
    Q_safe = Q + (jnp.finfo(dtype).eps ** 2 * jnp.trace(Q)) * eye
    T = jax.vmap(lambda col: solve3(Q_safe, col), in_axes=1, out_axes=1)(B)
    PM = PA - sum(P[:, :, j, None] * T[None, j, None, :] for j in range(3))
    omega = jnp.einsum("n,nac,nad->cd", w, PM, PM)
    norm = jnp.trace(omega)
    omega = omega / jnp.where(norm > 0, norm, 1)

    # The search picks a basin; only the final Newton step carries derivatives.
    omega_c = jax.lax.stop_gradient(omega)
    _, vectors = jnp.linalg.eigh(omega_c)
    E = math.sqrt(3) * jnp.swapaxes(vectors[:, :_STARTS], 0, 1).reshape(_STARTS, 3, 3)
    # The nearest eigenvectors once more, completed in the plane if the scene is planar.
    near = E[:_PLANE_STARTS]
    in_plane = _starts_in_plane(jnp.concatenate([near, -near], axis=0), Xs, w)
    starts = so3.project(jnp.concatenate([E, -E, in_plane], axis=0))
    sg = jax.lax.stop_gradient
    R, cost = search(starts, omega_c, _SCREEN_STEPS, newton=False)
    visible = _visible(_in_camera(R, T, Xs, rows=(2,))[0], w)
    kept = jnp.argsort(_screen_rank(R, cost, visible))[:KEPT]
    R, _ = search(R[kept], omega_c, _SEARCH_STEPS - _SCREEN_STEPS, newton=True)
    points = _in_camera(R, T, Xs)
    error = _object_error(points, u, w)
    visible = _visible(points[2], w)
    best = jnp.where(
        jnp.any(visible), jnp.argmin(jnp.where(visible, error, jnp.inf)), jnp.argmin(error)
    )
    # One exact Newton step from the winner (a constant): quadratic convergence, and the
    # derivative of the minimiser by the implicit function theorem.
    R_kept = R
    R = newton(sg(R[best]), omega)

    t = scale * (-T @ R.reshape(9)) - R @ centre
    # NaN anywhere in the points used gives NaN out (the search's argmin would hide it).
    bad = ~jnp.isfinite(jnp.sum(X) + jnp.sum(xy) + total) | nan_weight
    kept_R = sg(R_kept)
    kept_t = sg(scale * (-flat(kept_R) @ T.T) - kept_R @ centre)
    return (jnp.where(bad, jnp.nan, R), jnp.where(bad, jnp.nan, t)), (kept_R, kept_t)


# Problems solved together by one vmap: large batches go through a loop over chunks of
# this size. Small chunks pay the loops' per-operation overhead many times; larger ones
# leave the cache.
_CHUNK = 1024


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
    w = None
    if weights is not None:
        w = jnp.asarray(weights)
        check_trailing(name, "weights", w, (n,))
    named = [("X", X, 2), ("xy", xy, 2)] + ([] if w is None else [("weights", w, 1)])
    batch = batch_shape(name, named)
    # Flattened before the compiled solve: every batch shape of m problems shares it.
    R, t = _solve_batch(*_flatten(X, xy, w, batch, dtype))
    return _restore(R, t, batch, out_dtype)


# The casts and reshapes around the solve as one compiled call each: a dozen eager
# operations would cost more than solving one problem.
@functools.partial(jax.jit, static_argnames=("batch", "dtype"))
def _flatten(X: Array, xy: Array, w: Array | None, batch: tuple[int, ...], dtype) -> tuple:
    n, size = X.shape[-2], math.prod(batch)
    w = jnp.ones((n,), dtype) if w is None else w.astype(dtype)
    return (
        jnp.broadcast_to(X.astype(dtype), batch + (n, 3)).reshape(size, n, 3),
        jnp.broadcast_to(xy.astype(dtype), batch + (n, 2)).reshape(size, n, 2),
        jnp.broadcast_to(w, batch + (n,)).reshape(size, n),
    )


@functools.partial(jax.jit, static_argnames=("batch", "dtype"))
def _restore(R: Array, t: Array, batch: tuple[int, ...], dtype) -> tuple[Array, Array]:
    return R.reshape(batch + (3, 3)).astype(dtype), t.reshape(batch + (3,)).astype(dtype)
