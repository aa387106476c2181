r"""An aggregation multigrid preconditioner for the grounded graph Laplacians of averaging.

Rotation averaging solves (L_w + G) x = b with new edge weights w at every iteration,
weights that span orders of magnitude once a robust loss discounts outliers; on graphs
that are many hops across (view graphs of a scene walked through) L_w is ill-conditioned
and conjugate gradients with a diagonal preconditioner needs hundreds of iterations per
solve. A multigrid V-cycle fixes the long-range error that CG is slow on.

Set-up, once per graph structure (NumPy, on the host): the nodes are grouped into
aggregates, each a maximal-independent-set seed with its neighbours (about
degree + 1 nodes), level after level, until a few hundred aggregates are left. It
depends on the edges only, not on the weights, so it survives reweighting: at every
solve the coarse Laplacians are recomputed from the current weights by summing them
over the aggregates (the Galerkin product P^T A P of the piecewise-constant
prolongation P), which keeps every level a grounded Laplacian.

Preconditioner: one symmetric V-cycle, with damped Jacobi smoothing before and after
the coarse correction and a dense Cholesky solve on the coarsest level.

References:
    Vanek, Mandel, Brezina, "Algebraic multigrid by smoothed aggregation for second and
    fourth order elliptic problems", Computing 56 (1996), Sec. 3 (aggregation).
    Notay, "An aggregation-based algebraic multigrid method", ETNA 37 (2010).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ._linear import laplacian_apply as _laplacian
from ._linear import weighted_degree as _degree

# Stop coarsening at this many aggregates (a dense solve), or when a level shrinks less.
COARSEST = 200
MIN_REDUCTION = 1.5
JACOBI_DAMPING = 2 / 3
SWEEPS = 2


class Level(eqx.Module):
    """One coarsening step: node -> aggregate (n,), edge -> coarse edge (m,) (the last slot,
    ``coarse_nodes``-independent, collects the edges inside aggregates), the coarse edges
    (m_c, 2), and the number of aggregates."""

    aggregate: Array
    edge_map: Array
    coarse_edges: Array
    coarse_nodes: int = eqx.field(static=True)


def _csr(edges: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric adjacency (self-loops dropped): row starts (n + 1,), neighbours."""
    e = edges[edges[:, 0] != edges[:, 1]]
    src = np.concatenate([e[:, 0], e[:, 1]])
    dst = np.concatenate([e[:, 1], e[:, 0]])
    order = np.argsort(src, kind="stable")
    starts = np.searchsorted(src[order], np.arange(n + 1))
    return starts, dst[order]


def _neighbour_max(values: np.ndarray, starts: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """max of values over each node's neighbours (-inf for isolated nodes)."""
    out = np.full(len(starts) - 1, -np.inf)
    has = starts[1:] > starts[:-1]
    if neighbours.size:
        out[has] = np.maximum.reduceat(values[neighbours], starts[:-1][has])
    return out


def _aggregate(edges: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Aggregate index of every node: a maximal independent set (Luby) of seeds, and every
    other node with its highest-priority seed neighbour."""
    starts, neighbours = _csr(edges, n)
    counts = np.diff(starts)
    priority = rng.permutation(n).astype(float)
    seed = np.zeros(n, bool)
    undecided = np.ones(n, bool)
    while undecided.any():
        live = np.where(undecided, priority, -np.inf)
        wins = undecided & (priority > _neighbour_max(live, starts, neighbours))
        seed |= wins
        covered = wins.copy()
        covered[neighbours[np.repeat(wins, counts)]] = True  # seeds and their neighbours
        undecided &= ~covered
    best = _neighbour_max(np.where(seed, priority, -np.inf), starts, neighbours)
    node_of_priority = np.empty(n, np.int64)
    node_of_priority[priority.astype(np.int64)] = np.arange(n)
    index = np.cumsum(seed) - 1
    # A non-seed joins its best seed neighbour; a maximal independent set leaves none without.
    owner = np.where(seed, np.arange(n), node_of_priority[np.where(seed, 0, best).astype(np.int64)])
    return index[owner]


def build_hierarchy(edges, num_nodes: int, seed: int = 0) -> tuple[Level, ...]:
    """The aggregation levels of a graph, finest first (NumPy; see the module docstring)."""
    rng = np.random.default_rng(seed)
    levels = []
    e, n = np.asarray(edges, np.int64), num_nodes
    while n > COARSEST:
        aggregate = _aggregate(e, n, rng)
        n_coarse = int(aggregate.max()) + 1
        if n / n_coarse < MIN_REDUCTION:
            break
        a, b = aggregate[e[:, 0]], aggregate[e[:, 1]]
        between = a != b
        pairs = np.stack([np.minimum(a, b)[between], np.maximum(a, b)[between]], axis=1)
        pairs, inverse = np.unique(pairs, axis=0, return_inverse=True)
        edge_map = np.full(len(e), len(pairs))
        edge_map[between] = inverse.ravel()
        levels.append(
            Level(jnp.asarray(aggregate, jnp.int32), jnp.asarray(edge_map, jnp.int32),
                  jnp.asarray(pairs, jnp.int32), n_coarse)
        )  # fmt: skip
        e, n = pairs, n_coarse
    return tuple(levels)


def v_cycle(edges: Array, weights: Array, ground: Array, hierarchy: tuple[Level, ...]):
    """b -> M^-1 b, one symmetric V-cycle for (L_w + diag(ground)), b of shape (n, d)."""
    levels = []  # (edges, weights, ground, diagonal) of every level but the coarsest
    e, w, g = edges, weights, ground
    for level in hierarchy:
        levels.append((e, w, g, _degree(e, w, g.shape[0]) + g))
        n_edges = level.coarse_edges.shape[0]
        w = jax.ops.segment_sum(w, level.edge_map, num_segments=n_edges + 1)[:n_edges]
        g = jax.ops.segment_sum(g, level.aggregate, num_segments=level.coarse_nodes)
        e = level.coarse_edges
    n = g.shape[0]
    i, j = e[:, 0], e[:, 1]
    A = jnp.zeros((n, n), w.dtype).at[i, j].add(-w).at[j, i].add(-w)
    diag = _degree(e, w, n) + g
    # Cholesky succeeds when the least eigenvalue exceeds about n eps ||A|| (Demmel); a
    # ridge that size keeps float32 factorisations of ill-conditioned coarse Laplacians
    # finite and only touches modes the CG iterations resolve anyway.
    ridge = n * float(jnp.finfo(w.dtype).eps) * jnp.max(diag)
    factor = jax.scipy.linalg.cho_factor(A + jnp.diag(diag + ridge))

    def cycle(depth: int, b: Array) -> Array:
        if depth == len(levels):
            return jax.scipy.linalg.cho_solve(factor, b)
        e, w, g, diag = levels[depth]
        step = JACOBI_DAMPING / jnp.where(diag > 0, diag, 1)[:, None]
        x = step * b
        for _ in range(SWEEPS - 1):
            x = x + step * (b - _laplacian(e, w, g, x))
        level = hierarchy[depth]
        residual = b - _laplacian(e, w, g, x)
        coarse = jax.ops.segment_sum(residual, level.aggregate, num_segments=level.coarse_nodes)
        x = x + cycle(depth + 1, coarse)[level.aggregate]
        for _ in range(SWEEPS):
            x = x + step * (b - _laplacian(e, w, g, x))
        return x

    return lambda b: cycle(0, b)
