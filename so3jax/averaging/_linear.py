r"""The linear systems of rotation averaging: a grounded graph Laplacian and a connection Laplacian.

Gauss-Newton steps solve (L_w + G) x = b for x (n, 3), where L_w is the Laplacian of the
edge weights w and G = diag(gamma_a) grounds one anchor node per connected component.
Because b sums to zero over every component, the solution has x_a = 0 at the anchors
for any gamma_a > 0: grounding fixes the gauge exactly while keeping the matrix a
Laplacian plus a diagonal (which is what the preconditioners need).

Two solvers: ``"direct"``, a dense Cholesky factorisation (n^3 / 3 operations, for up to
about a thousand nodes), and ``"cg"``, preconditioned conjugate gradients on the
matrix-free operator (O(m) memory and work per iteration).

The conjugate gradients are written here rather than taken from ``lineax.CG``, whose
breakdown test |p.Ap| > 100 n eps |r.z| depends on the scale of the preconditioner: it
returns NaN on healthy SPD systems whenever a step length exceeds 1 / (100 n eps), which
in float32 is 55 for 500 nodes and below 1 for 1e5 (a multigrid preconditioner that
under-corrects one weak cut already gets there). Here a step stops the iteration only
when p.Ap is not positive and finite, and the iterate stays finite.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import Array


def _node_sum(values: Array, index: Array, n: int) -> Array:
    return jax.ops.segment_sum(values, index, num_segments=n)


def two_norm(x: Array) -> Array:
    """Euclidean norm of a whole array (lineax's stopping test on the residual)."""
    return jnp.sqrt(jnp.sum(x * x))


def weighted_degree(edges: Array, weights: Array, n: int) -> Array:
    """sum of the weights of the edges at each node, shape (n,)."""
    return _node_sum(weights, edges[:, 0], n) + _node_sum(weights, edges[:, 1], n)


def laplacian_apply(edges: Array, weights: Array, ground: Array, x: Array) -> Array:
    """(L_w + diag(ground)) x for x of shape (n, d): edge differences scattered back."""
    i, j = edges[:, 0], edges[:, 1]
    n = x.shape[0]
    flow = weights[:, None] * (x[i] - x[j])
    return _node_sum(flow, i, n) - _node_sum(flow, j, n) + ground[:, None] * x


def laplacian_dense(edges: Array, weights: Array, ground: Array, n: int) -> Array:
    """L_w + diag(ground) as a dense (n, n) matrix."""
    i, j = edges[:, 0], edges[:, 1]
    degree = weighted_degree(edges, weights, n)
    L = jnp.zeros((n, n), weights.dtype).at[i, j].add(-weights).at[j, i].add(-weights)
    return L + jnp.diag(degree + ground)


def solve_laplacian(
    edges: Array,
    weights: Array,
    ground: Array,
    b: Array,
    method: str,
    rtol: float,
    max_steps: int,
    hierarchy=None,
) -> tuple[Array, Array, Array]:
    """Solve (L_w + diag(ground)) x = b, b of shape (n, d).

    "cg" is preconditioned by a multigrid V-cycle when ``hierarchy`` (from
    ``_multigrid.build_hierarchy``) is given, by the diagonal otherwise.

    Returns:
        (x, converged, iterations): for "direct" always converged in 0 iterations
        (a non-finite factorisation shows as a non-finite x); for "cg" the test is
        ||residual||_2 <= rtol ||b||_2 within ``max_steps``.
    """
    n = b.shape[0]
    if method == "direct":
        A = laplacian_dense(edges, weights, ground, n)
        x = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(A), b)
        return x, jnp.array(True), jnp.array(0, jnp.int32)
    degree = weighted_degree(edges, weights, n) + ground
    if hierarchy:
        from ._multigrid import v_cycle  # _multigrid builds on this module's Laplacian

        precondition = v_cycle(edges, weights, ground, hierarchy)
    else:
        inv_diag = jnp.where(degree > 0, 1 / jnp.where(degree > 0, degree, 1), 1)

        def precondition(b):
            return b * inv_diag[:, None]

    return conjugate_gradients(
        lambda x: laplacian_apply(edges, weights, ground, x), precondition, b, rtol, max_steps
    )


def conjugate_gradients(
    apply: Callable[[Array], Array],
    precondition: Callable[[Array], Array],
    b: Array,
    rtol: float,
    max_steps: int,
) -> tuple[Array, Array, Array]:
    """Preconditioned CG for A x = b (A and M SPD, b any shape, one system), from x = 0.

    Stops when ||r||_2 <= rtol ||b||_2 (converged), after ``max_steps``, or on a step
    with p.Ap not positive and finite (breakdown: not converged, x kept).

    Returns:
        (x, converged, iterations).
    """
    atol = rtol * two_norm(b)
    zero = jnp.zeros((), b.dtype)

    def cond(state):
        _, r, _, _, rz, k, broken = state
        return (k < max_steps) & (two_norm(r) > atol) & (rz > 0) & ~broken

    def body(state):
        x, r, z, p, rz, k, _ = state
        Ap = apply(p)
        pAp = jnp.sum(p * Ap)
        broken = ~(jnp.isfinite(pAp) & (pAp > 0))
        alpha = jnp.where(broken, zero, rz / jnp.where(broken, 1, pAp))
        x = x + alpha * p
        r = r - alpha * Ap
        z_new = precondition(r)
        rz_new = jnp.sum(r * z_new)
        p = z_new + (rz_new / jnp.where(rz > 0, rz, 1)) * p
        return x, r, z_new, p, rz_new, k + 1, broken

    z = precondition(b)
    state = (jnp.zeros_like(b), b, z, z, jnp.sum(b * z), jnp.array(0, jnp.int32), jnp.array(False))
    x, r, _, _, _, k, broken = jax.lax.while_loop(cond, body, state)
    converged = (two_norm(r) <= atol) & ~broken & jnp.all(jnp.isfinite(x))
    return x, converged, k


# ---------------------------------------------------------------------------
# The chordal relaxation: a connection Laplacian acting on rows of X_i
# ---------------------------------------------------------------------------


def connection_apply(edges: Array, weights: Array, R_rel: Array, Y: Array) -> Array:
    """M Y for Y of shape (n, 3, d): M is the normal matrix of sum_k w_k |R_k^T y_i - y_j|^2,
    the chordal cost ||X_i R_k - X_j||_F^2 written row by row (y = a row of X_i)."""
    i, j = edges[:, 0], edges[:, 1]
    n = Y.shape[0]
    E = weights[:, None, None] * (jnp.swapaxes(R_rel, -1, -2) @ Y[i] - Y[j])
    return _node_sum(R_rel @ E, i, n) - _node_sum(E, j, n)


def connection_dense(edges: Array, weights: Array, R_rel: Array, free: Array) -> Array:
    """M restricted to the free nodes (identity rows and columns at the others), (3n, 3n)."""
    i, j = edges[:, 0], edges[:, 1]
    n = free.shape[0]
    eye = jnp.eye(3, dtype=R_rel.dtype)[None]
    w = weights[:, None, None]
    M = jnp.zeros((n, n, 3, 3), R_rel.dtype)
    M = M.at[i, i].add(w * eye).at[j, j].add(w * eye)
    M = M.at[i, j].add(-w * R_rel).at[j, i].add(-w * jnp.swapaxes(R_rel, -1, -2))
    M = M * (free[:, None] * free[None, :])[..., None, None]
    M = M + jnp.diag(1 - free)[..., None, None] * eye[None]
    return jnp.swapaxes(M, 1, 2).reshape(3 * n, 3 * n)


def solve_connection(
    edges: Array,
    weights: Array,
    R_rel: Array,
    anchors: Array,
    method: str,
    rtol: float,
    max_steps: int,
) -> tuple[Array, Array, Array]:
    """The chordal relaxation min sum_k w_k ||X_i R_k - X_j||_F^2 with X_a = I at the anchors.

    Returns:
        (X (n, 3, 3), converged, iterations), as ``solve_laplacian``.
    """
    n = anchors.shape[0]
    dtype = R_rel.dtype
    free = (~anchors).astype(dtype)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=dtype), (n, 3, 3))
    fixed = jnp.where(anchors[:, None, None], eye, 0)  # Y = X^T there
    rhs = -connection_apply(edges, weights, R_rel, fixed) * free[:, None, None]
    if method == "direct":
        M = connection_dense(edges, weights, R_rel, free)
        Y = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(M), rhs.reshape(3 * n, 3))
        Y = Y.reshape(n, 3, 3)
        converged, steps = jnp.array(True), jnp.array(0, jnp.int32)
    else:
        degree = weighted_degree(edges, weights, n)
        inv = jnp.where(free * degree > 0, 1 / jnp.where(free * degree > 0, degree, 1), 1)

        def apply(Y):
            masked = Y * free[:, None, None]
            MY = connection_apply(edges, weights, R_rel, masked) * free[:, None, None]
            return MY + Y * (1 - free)[:, None, None]

        Y, converged, steps = conjugate_gradients(
            apply, lambda Y: Y * inv[:, None, None], rhs, rtol, max_steps
        )
    X = jnp.swapaxes(Y * free[:, None, None] + fixed, -1, -2)
    return X, converged, steps
