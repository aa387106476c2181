r"""The minimal absolute-pose problem (P3P): up to four camera poses from three matches.

Lambda Twist (Persson and Nordberg, ECCV 2018). With unit bearings y_i and the unknown
depths lambda_i > 0 of the three points, congruence of the triangles gives three
quadrics lambda^T M_ij lambda = a_ij = |X_i - X_j|^2, i.e.
lambda_i^2 + lambda_j^2 + b_ij lambda_i lambda_j = a_ij with b_ij = -2 y_i . y_j.
Two homogeneous combinations D1 = a23 M12 - a12 M23, D2 = a23 M13 - a13 M23 span a
pencil of conics through the solutions; a real root g of the cubic det(D1 - g D2) = 0
gives a degenerate member D0, a pair of lines, each of which reduces the problem to one
quadratic. Every candidate's depths are refined by Gauss-Newton on the three quadrics,
and kept only if they satisfy them; the pose follows from the two triangles' frames.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from .._solvers.checks import batch_shape, check_trailing, work_dtype
from .._typing import Bool, Float, Real

_CUBIC_STEPS = 30  # Newton steps on the cubic (monotone from the start; a double root is slow)
_DEPTH_STEPS = 5  # Gauss-Newton steps on the depths (the paper: rarely more than two help)
_FIT_TOL = 10.0  # a kept solution satisfies the quadrics to 10 sqrt(eps), relative


def _cubic_root(b: Array, c: Array, d: Array) -> Array:
    """The smallest real root of g^3 + b g^2 + c g + d by Newton from a bracketing start.

    The start is the root of the quadratic model at the local maximum (if that is above
    0: the leftmost root), else at the local minimum (the rightmost root), else the
    inflection point (a monotone cubic); Newton then converges monotonically."""
    disc = b * b - 3 * c
    v = jnp.sqrt(jnp.maximum(disc, 0))
    t1 = (-b - v) / 3
    t2 = (-b + v) / 3
    k1 = ((t1 + b) * t1 + c) * t1 + d
    k2 = ((t2 + b) * t2 + c) * t2 + d
    v_safe = jnp.where(v > 0, v, 1)
    left = t1 - jnp.sqrt(jnp.maximum(k1, 0) / v_safe)
    right = t2 + jnp.sqrt(jnp.maximum(-k2, 0) / v_safe)
    g = jnp.where(disc > 0, jnp.where(k1 > 0, left, right), -b / 3)

    def newton(_, g):
        f = ((g + b) * g + c) * g + d
        df = (3 * g + 2 * b) * g + c
        ok = df != 0
        return g - jnp.where(ok, f / jnp.where(ok, df, 1), 0)

    return jax.lax.fori_loop(0, _CUBIC_STEPS, newton, g)


def _quadratic_roots(b: Array, c: Array) -> tuple[Array, Array, Array]:
    """Roots of tau^2 + b tau + c without cancellation, and whether they are real (a
    discriminant a few ulps below zero counts as a double root)."""
    disc = b * b - 4 * c
    real = disc >= -64 * jnp.finfo(b.dtype).eps * (b * b + 4 * jnp.abs(c))
    root = jnp.sqrt(jnp.maximum(disc, 0))
    q = -0.5 * (b + jnp.where(b >= 0, root, -root))
    q_ok = q != 0
    tau1 = q
    tau2 = jnp.where(q_ok, c / jnp.where(q_ok, q, 1), 0)
    return tau1, tau2, real


# Every kernel below works on scalar components (a 3-vector is a tuple of arrays, a
# 3x3 matrix a tuple of rows): under vmap the batch is then the only array axis, and
# XLA's elementwise loops run several times faster than on short (..., 3) axes.


def _dot(u, v):
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _sub(u, v):
    return (u[0] - v[0], u[1] - v[1], u[2] - v[2])


def _scale(s, u):
    return (s * u[0], s * u[1], s * u[2])


def _cross(u, v):
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def _det(M):
    return _dot(M[0], _cross(M[1], M[2]))


def _adjugate(M):
    """The adjugate of a 3x3 matrix (transposed cofactors), without division."""
    c0, c1, c2 = _cross(M[1], M[2]), _cross(M[2], M[0]), _cross(M[0], M[1])
    return tuple((c0[i], c1[i], c2[i]) for i in range(3))


def _trace_of_product(A, B):
    return sum(A[i][j] * B[j][i] for i in range(3) for j in range(3))


def _eigenvector(A, e):
    """A unit eigenvector of the symmetric 3x3 A for its simple eigenvalue e: the largest
    cross product of two rows of A - e I (the first of equal ones)."""
    B = tuple(tuple(A[i][j] - e if i == j else A[i][j] for j in range(3)) for i in range(3))
    c01, c02, c12 = _cross(B[0], B[1]), _cross(B[0], B[2]), _cross(B[1], B[2])
    n01, n02, n12 = _dot(c01, c01), _dot(c02, c02), _dot(c12, c12)
    first = (n01 >= n02) & (n01 >= n12)
    second = ~first & (n02 >= n12)
    best = tuple(
        jnp.where(first, x, jnp.where(second, y, z)) for x, y, z in zip(c01, c02, c12, strict=True)
    )
    size = jnp.sqrt(jnp.maximum(jnp.maximum(n01, n02), n12))
    return _scale(1 / jnp.where(size > 0, size, 1), best)


def _refine_depths(lam, y, a):
    """Newton on the three congruence equations |lambda_i y_i - lambda_j y_j|^2 = a_ij,
    a = (a12, a13, a23), for the depth components lam = (l1, l2, l3) of every candidate,
    written on the difference vectors rather than on the cosines (2 + b_ij cancels for
    close rays). Each pair involves two depths, so the Jacobian
    [[A, B, 0], [C, 0, D], [0, E, F]] is solved by its cofactors (det = -ADE - BCF)."""

    def differences(lam):
        p = [_scale(l, y[i]) for i, l in enumerate(lam)]
        return _sub(p[0], p[1]), _sub(p[0], p[2]), _sub(p[1], p[2])

    def residual(d):
        return tuple(_dot(d[k], d[k]) - a[k] for k in range(3))

    def step(_, lam):
        d = differences(lam)
        r0, r1, r2 = residual(d)
        A, B = 2 * _dot(d[0], y[0]), -2 * _dot(d[0], y[1])
        C, D = 2 * _dot(d[1], y[0]), -2 * _dot(d[1], y[2])
        E, F = 2 * _dot(d[2], y[1]), -2 * _dot(d[2], y[2])
        det = -A * D * E - B * C * F
        ok = jnp.abs(det) > 0
        inv = jnp.where(ok, 1 / jnp.where(ok, det, 1), 0)
        new = (
            lam[0] - inv * (-D * E * r0 - B * F * r1 + B * D * r2),
            lam[1] - inv * (-C * F * r0 + A * F * r1 - A * D * r2),
            lam[2] - inv * (C * E * r0 - A * E * r1 - B * C * r2),
        )
        # Keep a step only if it does not increase the residual (near a singular J).
        s0, s1, s2 = residual(differences(new))
        keep = (s0 * s0 + s1 * s1 + s2 * s2 <= r0 * r0 + r1 * r1 + r2 * r2) & _finite(new)
        return tuple(jnp.where(keep, n, o) for n, o in zip(new, lam, strict=True))

    return jax.lax.fori_loop(0, _DEPTH_STEPS, step, lam)


def _finite(u):
    return jnp.isfinite(u[0]) & jnp.isfinite(u[1]) & jnp.isfinite(u[2])


def _frame(u, v):
    """Orthonormal frame (e1, e2, e3) of two independent vectors: u, then v made
    orthogonal (Gram-Schmidt twice: once loses orthogonality when v is nearly parallel
    to u)."""
    e1 = _scale(1 / jnp.sqrt(_dot(u, u)), u)
    w = _sub(v, _scale(_dot(v, e1), e1))
    w = _sub(w, _scale(_dot(w, e1), e1))
    e2 = _scale(1 / jnp.sqrt(_dot(w, w)), w)
    return e1, e2, _cross(e1, e2)


def p3p_one(X: Array, xy: Array) -> tuple[Array, Array, Array]:
    """``p3p`` of one problem: X (3, 3), xy (3, 2) -> R (4, 3, 3), t (4, 3), valid (4,)."""
    dtype = X.dtype
    eps = jnp.finfo(dtype).eps
    y = []
    for i in range(3):
        inv = 1 / jnp.sqrt(xy[i, 0] * xy[i, 0] + xy[i, 1] * xy[i, 1] + 1)
        y.append((xy[i, 0] * inv, xy[i, 1] * inv, inv))
    Xs = [tuple(X[i, k] for k in range(3)) for i in range(3)]
    d12, d13, d23 = _sub(Xs[0], Xs[1]), _sub(Xs[0], Xs[2]), _sub(Xs[1], Xs[2])
    a12, a13, a23 = _dot(d12, d12), _dot(d13, d13), _dot(d23, d23)
    b12, b13, b23 = -2 * _dot(y[0], y[1]), -2 * _dot(y[0], y[2]), -2 * _dot(y[1], y[2])
    a = (a12, a13, a23)
    normal = _cross(d12, d13)
    # Collinear world points (or coincident ones) leave the rotation about their line free.
    proper = _dot(normal, normal) > (16 * eps) ** 2 * a12 * a13

    zero = jnp.zeros_like(a12)
    D1 = (
        (a23, 0.5 * a23 * b12, zero),
        (0.5 * a23 * b12, a23 - a12, -0.5 * a12 * b23),
        (zero, -0.5 * a12 * b23, -a12),
    )
    D2 = (
        (a23, zero, 0.5 * a23 * b13),
        (zero, -a13, -0.5 * a13 * b23),
        (0.5 * a23 * b13, -0.5 * a13 * b23, a23 - a13),
    )
    # det(D1 - g D2) = -det(D2) g^3 + c2 g^2 - c1 g + det(D1), with the adjugate traces.
    det1, det2 = _det(D1), _det(D2)
    c1 = _trace_of_product(_adjugate(D1), D2)
    c2 = _trace_of_product(_adjugate(D2), D1)
    lead = -det2
    lead_ok = jnp.abs(lead) > 0
    inv_lead = 1 / jnp.where(lead_ok, lead, 1)
    g = _cubic_root(c2 * inv_lead, -c1 * inv_lead, det1 * inv_lead)
    A = tuple(tuple(D1[i][j] - g * D2[i][j] for j in range(3)) for i in range(3))

    # A has the eigenvalue 0; the others solve e^2 - tr(A) e + (sum of 2x2 minors) = 0.
    minors = (
        A[0][0] * A[1][1] - A[0][1] ** 2 + A[0][0] * A[2][2] - A[0][2] ** 2
        + A[1][1] * A[2][2] - A[1][2] ** 2
    )  # fmt: skip
    e1, e2, _ = _quadratic_roots(-(A[0][0] + A[1][1] + A[2][2]), minors)
    swap = jnp.abs(e1) < jnp.abs(e2)
    e1, e2 = jnp.where(swap, e2, e1), jnp.where(swap, e1, e2)
    v1, v2 = _eigenvector(A, e1), _eigenvector(A, e2)
    e1_ok = e1 != 0
    ratio = -e2 / jnp.where(e1_ok, e1, 1)
    s_abs = jnp.sqrt(jnp.maximum(ratio, 0))

    candidates, oks = [], []
    for s in (s_abs, -s_abs):
        # The line (v1 - s v2) . lambda = 0 as lambda_1 = w0 lambda_2 + w1 lambda_3.
        den = s * v2[0] - v1[0]
        den_ok = den != 0
        inv_den = 1 / jnp.where(den_ok, den, 1)
        w0 = (v1[1] - s * v2[1]) * inv_den
        w1 = (v1[2] - s * v2[2]) * inv_den
        # a13 (quadric 12) - a12 (quadric 13) = 0 on the line, in tau = lambda_3 / lambda_2.
        qa = (a13 - a12) * w1 * w1 - a12 * b13 * w1 - a12
        qb = 2 * (a13 - a12) * w0 * w1 + a13 * b12 * w1 - a12 * b13 * w0
        qc = (a13 - a12) * w0 * w0 + a13 * b12 * w0 + a13
        qa_ok = qa != 0
        inv_qa = 1 / jnp.where(qa_ok, qa, 1)
        tau1, tau2, _ = _quadratic_roots(qb * inv_qa, qc * inv_qa)
        for tau in (tau1, tau2):
            depth_sq = a23 / (tau * (b23 + tau) + 1)
            l2 = jnp.sqrt(jnp.maximum(depth_sq, 0))
            l3 = tau * l2
            l1 = w0 * l2 + w1 * l3
            candidates.append((l1, l2, l3))
            oks.append(den_ok & qa_ok & (tau > 0) & (depth_sq > 0) & e1_ok)
    # The four candidates side by side: each component has shape (4,). Rounding may
    # push a real double root off the real line or a depth a little negative: every
    # finite candidate is refined, and the congruence test decides.
    lam = tuple(jnp.abs(jnp.stack([c[k] for c in candidates])) for k in range(3))
    ok = jnp.stack(oks) & lead_ok & proper
    usable = ok & _finite(lam)
    lam = _refine_depths(tuple(jnp.where(usable, l, 1) for l in lam), y, a)

    P = [_scale(lam[i], y[i]) for i in range(3)]  # the camera points, components (4,)
    diffs = (_sub(P[0], P[1]), _sub(P[0], P[2]), _sub(P[1], P[2]))
    res = [(_dot(diffs[k], diffs[k]) - a[k]) / a[k] for k in range(3)]
    size = jnp.maximum(jnp.maximum(jnp.abs(res[0]), jnp.abs(res[1])), jnp.abs(res[2]))
    positive = (lam[0] > 0) & (lam[1] > 0) & (lam[2] > 0)
    ok = ok & (size <= _FIT_TOL * jnp.sqrt(eps)) & positive & _finite(lam)
    # Several candidates may converge to one solution: keep the best refined of them.
    gap = functools.reduce(
        jnp.maximum, [jnp.abs(lam[k][:, None] - lam[k][None, :]) for k in range(3)]
    )
    largest = jnp.maximum(jnp.maximum(lam[0], lam[1]), lam[2])
    close = gap <= _FIT_TOL * jnp.sqrt(eps) * largest[:, None]
    index = jnp.arange(4)
    preferred = (size[None, :] < size[:, None]) | (
        (size[None, :] == size[:, None]) & (index[None, :] < index[:, None])
    )
    ok = ok & ~jnp.any(close & preferred & ok[None, :], axis=-1)

    # Invalid slots get a fixed proper triangle: finite poses, not used.
    filler = ((0.0, 0.0, 1.0), (1.0, 0.0, 1.0), (0.0, 1.0, 1.0))
    P = [tuple(jnp.where(ok, c, f) for c, f in zip(P[i], filler[i], strict=True)) for i in range(3)]
    identity = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    world = tuple(
        tuple(jnp.where(proper, c, f) for c, f in zip(e, unit, strict=True))
        for e, unit in zip(_frame(d12, d13), identity, strict=True)
    )
    camera = _frame(_sub(P[0], P[1]), _sub(P[0], P[2]))
    # R = [camera frame] [world frame]^T, the frames' vectors as columns.
    R = tuple(
        tuple(sum(camera[k][i] * world[k][j] for k in range(3)) for j in range(3)) for i in range(3)
    )
    centroid_X = tuple((Xs[0][k] + Xs[1][k] + Xs[2][k]) / 3 for k in range(3))
    centroid_P = tuple((P[0][k] + P[1][k] + P[2][k]) / 3 for k in range(3))
    t = _sub(centroid_P, tuple(_dot(R[i], centroid_X) for i in range(3)))
    ok = ok & functools.reduce(jnp.logical_and, [_finite(row) for row in R]) & _finite(t)
    R = jnp.stack([jnp.stack(row, axis=-1) for row in R], axis=-2)
    R = jnp.where(ok[:, None, None], R, jnp.eye(3, dtype=dtype))
    t = jnp.where(ok[:, None], jnp.stack(t, axis=-1), 0)
    return R, t, ok


# Compiled once: an eager vmap would dispatch (and compile) each primitive on its own.
_p3p_batch = jax.jit(jax.vmap(p3p_one))


def p3p(
    X: Real[ArrayLike, "*#batch 3 3"], xy: Real[ArrayLike, "*#batch 3 2"]
) -> tuple[Float[Array, "*batch 4 3 3"], Float[Array, "*batch 4 3"], Bool[Array, "*batch 4"]]:
    r"""The camera poses that project three world points onto three image points (P3P).

    Finds every (R, t) with X_cam,i = R X_i + t = lambda_i (x_i, y_i, 1) / |(x_i, y_i, 1)|
    and lambda_i > 0 (world to camera, the camera looks down +z): at most four. Lambda
    Twist: the three triangle-congruence quadrics in the depths lambda_i, one degenerate
    conic of their pencil from a cubic, two quadratics, then Gauss-Newton on the depths
    and the rotation from the frames of the world and camera triangles.

    Args:
        X: three world points per problem, shape (..., 3, 3) (a point per row).
        xy: their normalised image coordinates ((u - cx) / fx, (v - cy) / fy), shape
            (..., 3, 2). Batch axes broadcast.

    Returns:
        (R, t, valid): rotations (..., 4, 3, 3), translations (..., 4, 3), and which of
        the four slots hold a solution, (..., 4) bool; the solutions come first in no
        particular order. Invalid slots hold R = I, t = 0. Three collinear (or
        coincident) world points, within 16 eps of the triangle's angle, leave the
        rotation about their line free: every slot is invalid. NaN input gives no
        valid slot (never NaN output). Accuracy: float64 keeps 1e-12 or better on
        generic triangles and about 1e-10 on narrow views (0.2 degrees) and nearly
        collinear triangles; float32 keeps about 1e-5 on generic ones but loses most
        of its digits on such near-degenerate ones (compute those in float64).

    Examples:
        >>> X = jnp.array([[0.0, 0, 5], [1, 0, 6], [0, 1, 4]])
        >>> xy = X[:, :2] / X[:, 2:]
        >>> R, t, valid = fitting.p3p(X, xy)
        >>> true = valid & jnp.all(jnp.abs(R - jnp.eye(3)[None]) < 1e-4, axis=(1, 2))
        >>> print(valid, bool(true.any()))
        [ True  True False False] True

    References:
        M. Persson and K. Nordberg, "Lambda Twist: An Accurate Fast Robust Perspective
        Three Point (P3P) Solver", ECCV 2018.
    """
    name = "p3p"
    X, xy = jnp.asarray(X), jnp.asarray(xy)
    check_trailing(name, "X", X, (3, 3))
    check_trailing(name, "xy", xy, (3, 2))
    out_dtype, dtype = work_dtype(name, X, xy)
    batch = batch_shape(name, [("X", X, 2), ("xy", xy, 2)])
    size = math.prod(batch)  # not -1: ambiguous for an empty batch
    X = jnp.broadcast_to(X.astype(dtype), batch + (3, 3)).reshape(size, 3, 3)
    xy = jnp.broadcast_to(xy.astype(dtype), batch + (3, 2)).reshape(size, 3, 2)
    R, t, valid = _p3p_batch(X, xy)
    return (
        R.reshape(batch + (4, 3, 3)).astype(out_dtype),
        t.reshape(batch + (4, 3)).astype(out_dtype),
        valid.reshape(batch + (4,)),
    )
