r"""Robust pose estimation from matches with outliers: batched RANSAC with MSAC scoring.

Each round draws ``samples_per_round`` minimal samples (three distinct matches) per
problem, solves each in closed form (``p3p`` for cameras, up to four poses; Kabsch for
3D-3D), and scores every hypothesis against every match with MSAC, the truncated squared
residual sum_i min(e_i^2, tau^2) (Torr and Zisserman 2000). Rounds go on in a
``lax.while_loop`` until the number of samples drawn reaches the adaptive bound
log(1 - confidence) / log(1 - w^3), w the inlier ratio of the best hypothesis so far,
or the cap; the problems of a batch share the rounds of each iteration (those still
searching get more, ``_sampling``), and each problem's result is that of its own
sequential loop. The best hypothesis is then improved by local optimisation (Chum,
Matas and Kittler 2003): a least-squares refit on its inliers, kept if it scores
better, then the inliers of that pose and a final refit on them.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

import so3jax as so3

from .._solvers.checks import batch_shape, check_same_count, check_trailing, work_dtype
from .._solvers.results import RESULTS
from ._fit import fit_camera_prepared, fit_rigid
from ._options import FitOptions
from ._p3p import p3p_one
from ._residuals import normalised_coordinates, pinhole, pinhole_in_front
from ._sampling import pooled_search
from ._status import PoseFit

# Local optimisation rounds: refit on the inliers, rescore, refit on the new inliers.
_REFITS = 2
# Poses scored per P3P sample, on average over a round (of at most four).
_POSES_PER_SAMPLE = 3


class RansacFit(eqx.Module):
    """The outcome of ``ransac_camera_pose`` or ``ransac_rigid`` (batch shape in front).

    Attributes:
        fit: the final least-squares refit on the inliers, a ``PoseFit``; its ``result``
            is the problem's status (``underdetermined`` when fewer than
            ``min_inliers`` matches agree with the pose).
        inliers: the matches within the threshold of the final pose (and in front of
            the camera), shape (..., n) bool.
        hypotheses: minimal samples drawn and scored, shape (...) int: a multiple of
            ``samples_per_round``, at most the cap rounded up to one.
    """

    fit: PoseFit
    inliers: Array
    hypotheses: Array


def _transform(R: Array, t: Array, X: Array) -> tuple[Array, Array, Array]:
    """The components of R X + t for poses (..., 3, 3), (..., 3) and points (..., n, 3),
    each (..., n). Written out per component: scoring every hypothesis against every
    match is the inner loop, and XLA runs a batched einsum over the short axes of 3
    several times slower than these elementwise sums."""
    X0, X1, X2 = X[..., 0], X[..., 1], X[..., 2]

    def row(i: int) -> Array:
        r = R[..., i, :, None]
        return r[..., 0, :] * X0 + r[..., 1, :] * X1 + r[..., 2, :] * X2 + t[..., i, None]

    return row(0), row(1), row(2)


def _msac(e2: Array, ok: Array, thr_sq: Array) -> tuple[Array, Array, Array]:
    """(MSAC cost, inlier count, inlier mask) over the last axis of squared residuals."""
    inlier = ok & (e2 < thr_sq)
    return jnp.sum(jnp.where(inlier, e2, thr_sq), axis=-1), jnp.sum(inlier, axis=-1), inlier


def _locally_optimise(
    R: Array,
    t: Array,
    score: Callable[[Array, Array], tuple[Array, Array, Array]],
    refit: Callable[[Array, Array, Array, Array], PoseFit],
    min_inliers: Array,
) -> tuple[PoseFit, Array]:
    """Refit on the inliers of the batch of poses (R, t), keep what scores better, and
    end with a refit on the inliers of the kept pose."""
    cost, _, mask = score(R, t)
    blank = jax.eval_shape(refit, R, t, mask, jnp.array(True))
    fit = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), blank)

    def step(i, carry):
        R, t, cost, _ = carry
        _, _, mask = score(R, t)
        # Only the last refit's status is returned: the others skip its certificate.
        fit = refit(R, t, mask, i == _REFITS - 1)
        new_cost, _, _ = score(fit.R, fit.t)
        better = new_cost <= cost
        R = jnp.where(better[:, None, None], fit.R, R)
        t = jnp.where(better[:, None], fit.t, t)
        return R, t, jnp.minimum(new_cost, cost), fit

    *_, fit = jax.lax.fori_loop(0, _REFITS, step, (R, t, cost, fit))
    _, count, inliers = score(fit.R, fit.t)
    result = jax.vmap(lambda ok, r: RESULTS.where(ok, r, RESULTS.underdetermined))(
        count >= min_inliers, fit.result
    )
    return eqx.tree_at(lambda f: f.result, fit, result), inliers


def _estimate(
    keys, data, residuals, hypothesize, refit, thr_sq, confidence, samples, max_rounds, min_inliers
) -> RansacFit:
    """RANSAC over a batch of problems. ``data``: arrays with the problems along axis 0
    and the matches along axis 1; ``residuals(R, t, *data) -> (e2, ok)`` (squared
    residuals and validity, matches last); ``hypothesize(idx, *problem) -> (R, t,
    valid)`` the minimal-sample poses of one problem; ``refit(R, t, mask) -> PoseFit``
    of the batch."""
    n = data[0].shape[1]

    def round_best(idx, *problem):
        R, t, valid = hypothesize(idx, *problem)
        e2, ok = residuals(R, t, *(x[None] for x in problem))
        cost, count, _ = _msac(e2, ok, thr_sq)
        cost = jnp.where(valid, cost, jnp.inf)
        i = jnp.argmin(cost)
        return cost[i], count[i], R[i], t[i]

    R, t, drawn = pooled_search(keys, data, round_best, n, confidence, samples, max_rounds)

    def score_batch(R, t):
        e2, ok = residuals(R, t, *data)
        return _msac(e2, ok, thr_sq)

    fit, inliers = _locally_optimise(R, t, score_batch, refit, min_inliers)
    return RansacFit(fit, inliers, drawn)


@eqx.filter_jit
def _ransac_camera(
    keys, X, uv, camera, threshold, confidence, samples, max_rounds, min_inliers, options
) -> RansacFit:
    fx, fy, cx, cy = (1, 1, 0, 0) if camera is None else (camera[k] for k in range(4))

    def residuals(R: Array, t: Array, X: Array, uv: Array, xy: Array) -> tuple[Array, Array]:
        x, y, z = _transform(R, t, X)
        front = z > 0
        inv_z = 1 / jnp.where(front, z, 1)
        ex = fx * (x * inv_z) + cx - uv[..., 0]
        ey = fy * (y * inv_z) + cy - uv[..., 1]
        return ex * ex + ey * ey, front

    def hypothesize(idx, X, uv, xy):
        R, t, valid = jax.vmap(p3p_one)(X[idx], xy[idx])
        R, t, valid = R.reshape(-1, 3, 3), t.reshape(-1, 3), valid.reshape(-1)
        # Only the valid poses go on to scoring, at most _POSES_PER_SAMPLE per sample on
        # average (P3P gives about two): half of the slots hold no pose.
        keep = _POSES_PER_SAMPLE * idx.shape[0]
        (slots,) = jnp.nonzero(valid, size=keep, fill_value=0)
        return R[slots], t[slots], valid[slots] & (jnp.arange(keep) < jnp.sum(valid))

    def refit(R, t, mask, certify):
        return fit_camera_prepared(X, uv, pinhole, camera, R, t, mask.astype(X.dtype),
                                   pinhole_in_front, options, certify)  # fmt: skip

    data = (X, uv, normalised_coordinates(uv, camera))
    return _estimate(keys, data, residuals, hypothesize, refit, threshold * threshold,
                     confidence, samples, max_rounds, min_inliers)  # fmt: skip


@eqx.filter_jit
def _ransac_rigid(
    keys, P, Q, threshold, confidence, samples, max_rounds, min_inliers, options
) -> RansacFit:
    def residuals(R: Array, t: Array, P: Array, Q: Array) -> tuple[Array, Array]:
        x, y, z = _transform(R, t, P)
        ex, ey, ez = x - Q[..., 0], y - Q[..., 1], z - Q[..., 2]
        e2 = ex * ex + ey * ey + ez * ez
        return e2, jnp.ones(e2.shape, bool)

    def hypothesize(idx, P, Q):
        _, R, t = so3.umeyama(Q[idx], P[idx], with_scale=False)
        valid = jnp.all(jnp.isfinite(R), axis=(-2, -1)) & jnp.all(jnp.isfinite(t), axis=-1)
        return R, t, valid

    def refit(R, t, mask, certify):
        del certify  # the rigid fit's certificate (Kabsch) costs little
        return fit_rigid(P, Q, R, t, weights=mask.astype(P.dtype), options=options)

    return _estimate(keys, (P, Q), residuals, hypothesize, refit, threshold * threshold,
                     confidence, samples, max_rounds, min_inliers)  # fmt: skip


def _flatten(batch: tuple[int, ...], *arrays: Array) -> list[Array]:
    size = math.prod(batch)  # not -1: ambiguous for an empty batch
    return [
        jnp.broadcast_to(x, batch + x.shape[-2:]).reshape((size,) + x.shape[-2:]) for x in arrays
    ]


def _unflatten(batch: tuple[int, ...], out: RansacFit, out_dtype) -> RansacFit:
    def restore(x):
        x = x.reshape(batch + x.shape[1:])
        return x.astype(out_dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x

    return jax.tree_util.tree_map(restore, out)


def _check_options(name: str, n: int, confidence: float, max_hypotheses: int,
                   samples_per_round: int) -> int:  # fmt: skip
    if n < 3:
        raise ValueError(f"{name}: needs at least 3 matches per problem, got n = {n}")
    if not 0 < confidence < 1:
        raise ValueError(f"{name}: confidence must be in (0, 1), got {confidence!r}")
    if samples_per_round < 1 or max_hypotheses < 1:
        raise ValueError(
            f"{name}: samples_per_round and max_hypotheses must be positive, got "
            f"{samples_per_round} and {max_hypotheses}"
        )
    return -(-max_hypotheses // samples_per_round)


def ransac_camera_pose(
    key: ArrayLike,
    X: ArrayLike,
    uv: ArrayLike,
    camera: ArrayLike | None = None,
    *,
    threshold: float = 4.0,
    confidence: float = 0.999,
    max_hypotheses: int = 10_000,
    samples_per_round: int = 128,
    min_inliers: int = 6,
    options: FitOptions = FitOptions(),
) -> RansacFit:
    r"""Camera pose from 2D-3D matches with outliers: RANSAC on ``p3p``, MSAC scoring.

    X_cam = R X + t (world to camera, pinhole looking down +z). Every hypothesis of a
    round (``samples_per_round`` random triples, up to four ``p3p`` poses each) is scored
    with sum_i min(e_i^2, threshold^2), e_i the reprojection error; a point behind the
    camera costs threshold^2 and is an outlier. Rounds stop once the samples drawn
    reach log(1 - confidence) / log(1 - w^3) (w: the best hypothesis's inlier ratio) or
    ``max_hypotheses``; the best pose is then refined by ``fit_camera_pose`` on its
    inliers (always from that pose), kept if it scores better, and refitted on the
    inliers of the kept pose.

    Args:
        key: a ``jax.random`` key; one split per problem.
        X: world points, shape (..., n, 3), n >= 3.
        uv: image points, shape (..., n, 2) (batch axes broadcast with those of X).
        camera: pinhole intrinsics (fx, fy, cx, cy), shape (4,), shared by the batch;
            None: uv are normalised image coordinates.
        threshold: inlier threshold on the reprojection error, in pixels (in normalised
            units when ``camera`` is None: scale it by 1 / f).
        confidence: probability of drawing at least one all-inlier sample.
        max_hypotheses: cap on the minimal samples per problem (rounded up to a
            multiple of ``samples_per_round``).
        samples_per_round: minimal samples drawn and scored together in one round.
        min_inliers: fewer final inliers than this is ``underdetermined``.
        options: ``FitOptions`` of the refits (least squares on the inliers by default).

    Returns:
        A ``RansacFit`` (poses in the dtype of X). ``fit.success`` needs the final refit
        to succeed and at least ``min_inliers`` inliers.

    Examples:
        >>> d = fitting.synthetic_pnp_problems(np.random.default_rng(0), 1, 50)
        >>> uv = d.uv.copy(); uv[0, :20] = np.random.default_rng(1).uniform(0, 480, (20, 2))
        >>> out = fitting.ransac_camera_pose(jax.random.key(0), d.X, uv, d.intrinsics)
        >>> print(bool(out.fit.success[0]), int(out.inliers[0, 20:].sum()))
        True 30

    References:
        M. A. Fischler and R. C. Bolles, "Random sample consensus", CACM 1981;
        P. H. S. Torr and A. Zisserman, "MLESAC", CVIU 2000 (the MSAC cost);
        O. Chum, J. Matas and J. Kittler, "Locally optimized RANSAC", DAGM 2003.
    """
    name = "ransac_camera_pose"
    X, uv = jnp.asarray(X), jnp.asarray(uv)
    check_trailing(name, "X", X, ("n", 3))
    check_trailing(name, "uv", uv, ("n", 2))
    check_same_count(name, ("X", X, -2), ("uv", uv, -2))
    out_dtype, dtype = work_dtype(name, X, uv)
    batch = batch_shape(name, [("X", X, 2), ("uv", uv, 2)])
    max_rounds = _check_options(name, X.shape[-2], confidence, max_hypotheses,
                                samples_per_round)  # fmt: skip
    if camera is not None:
        camera = jnp.asarray(camera)
        check_trailing(name, "camera", camera, (4,))
        if camera.ndim != 1:
            raise ValueError(f"{name}: expected camera of shape (4,), got {camera.shape}")
        camera = camera.astype(dtype)
    X, uv = _flatten(batch, X.astype(dtype), uv.astype(dtype))
    keys = jax.random.split(jnp.asarray(key), X.shape[0])
    out = _ransac_camera(keys, X, uv, camera, jnp.asarray(threshold, dtype),
                         jnp.asarray(confidence, dtype), samples_per_round,
                         jnp.asarray(max_rounds), jnp.asarray(min_inliers), options)  # fmt: skip
    return _unflatten(batch, out, out_dtype)


def ransac_rigid(
    key: ArrayLike,
    P: ArrayLike,
    Q: ArrayLike,
    *,
    threshold: float,
    confidence: float = 0.999,
    max_hypotheses: int = 10_000,
    samples_per_round: int = 128,
    min_inliers: int = 6,
    options: FitOptions = FitOptions(),
) -> RansacFit:
    r"""Rigid 3D-3D alignment q_i = R p_i + t with outliers: RANSAC on three-point Kabsch.

    As ``ransac_camera_pose``, with one hypothesis per sample (``so3jax.umeyama`` of
    the three pairs, without scale), the residual e_i = |R p_i + t - q_i| and
    ``fit_rigid`` for the refits.

    Args:
        key: a ``jax.random`` key; one split per problem.
        P: source points, shape (..., n, 3), n >= 3.
        Q: target points, shape (..., n, 3) (batch axes broadcast with those of P).
        threshold: inlier threshold on e_i, in the points' units.
        confidence, max_hypotheses, samples_per_round, min_inliers, options: as in
            ``ransac_camera_pose``.

    Returns:
        A ``RansacFit`` (poses in the dtype of P).

    Examples:
        >>> d = fitting.synthetic_rigid_problems(np.random.default_rng(0), 1, 40,
        ...                                      outlier_fraction=0.5)
        >>> out = fitting.ransac_rigid(jax.random.key(0), d.P, d.Q, threshold=0.05)
        >>> print(bool(out.fit.success[0]), bool((out.inliers == d.inlier).all()))
        True True
    """
    name = "ransac_rigid"
    P, Q = jnp.asarray(P), jnp.asarray(Q)
    check_trailing(name, "P", P, ("n", 3))
    check_trailing(name, "Q", Q, ("n", 3))
    check_same_count(name, ("P", P, -2), ("Q", Q, -2))
    out_dtype, dtype = work_dtype(name, P, Q)
    batch = batch_shape(name, [("P", P, 2), ("Q", Q, 2)])
    max_rounds = _check_options(name, P.shape[-2], confidence, max_hypotheses,
                                samples_per_round)  # fmt: skip
    P, Q = _flatten(batch, P.astype(dtype), Q.astype(dtype))
    keys = jax.random.split(jnp.asarray(key), P.shape[0])
    out = _ransac_rigid(keys, P, Q, jnp.asarray(threshold, dtype),
                        jnp.asarray(confidence, dtype), samples_per_round,
                        jnp.asarray(max_rounds), jnp.asarray(min_inliers), options)  # fmt: skip
    return _unflatten(batch, out, out_dtype)
