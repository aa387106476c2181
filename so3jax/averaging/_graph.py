"""View-graph structure: connected components (traceable) and chained rotations.

Convention (g2o / gtsam between factors): R_i is body-to-world and the measurement of
edge k = (i, j) is R_rel[k] ≈ R_i^T R_j.
"""

from __future__ import annotations

from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

# ---------------------------------------------------------------------------
# Structure of a graph, traceable
# ---------------------------------------------------------------------------


def component_labels(edges: Array, num_nodes: int) -> Array:
    """The connected component of every node, labelled by its smallest node index.

    Min-label propagation along the edges with pointer jumping (labels[labels]) in a
    ``lax.while_loop``: traceable, a few rounds for well-connected graphs and at most
    the graph's diameter. Isolated nodes are their own component.

    Args:
        edges: (m, 2) integer node indices in [0, num_nodes).
        num_nodes: n.

    Returns:
        (n,) int32 labels; node a is the anchor of its component iff labels[a] == a.

    Examples:
        >>> print(averaging.component_labels(jnp.array([[0, 1], [3, 2], [1, 4]]), 6))
        [0 0 2 2 0 5]
    """
    i, j = edges[:, 0], edges[:, 1]

    def body(state):
        labels, _ = state
        low = jnp.minimum(labels[i], labels[j])
        new = labels.at[i].min(low).at[j].min(low)
        new = new[new]
        return new, jnp.any(new != labels)

    start = jnp.arange(num_nodes, dtype=jnp.int32)
    labels, _ = jax.lax.while_loop(lambda s: s[1], body, (start, jnp.array(True)))
    return labels


def chain_rotations(edges: np.ndarray, R_rel: np.ndarray, num_nodes: int) -> np.ndarray:
    """Compose the measurements along a breadth-first spanning tree from node 0.

    R_0 = I, then R_j = R_i R_ij (or R_i = R_j R_ij^T against the edge direction), each
    edge taken in file order. For noise-free edges this is the ground truth.

    Returns:
        (n, 3, 3) rotations (NumPy, float64); nodes not reached from 0 are NaN.

    Examples:
        >>> R = averaging.chain_rotations(np.array([[0, 1]]), so3.rz(0.5)[None], 2)
        >>> print(np.allclose(R[1], so3.rz(0.5)))
        True
    """
    edges = np.asarray(edges)
    R_rel = np.asarray(R_rel, dtype=np.float64)
    adjacency: list[list[tuple[int, int, bool]]] = [[] for _ in range(num_nodes)]
    for k, (i, j) in enumerate(edges):
        adjacency[i].append((j, k, True))
        adjacency[j].append((i, k, False))
    R = np.full((num_nodes, 3, 3), np.nan)
    R[0] = np.eye(3)
    seen = np.zeros(num_nodes, dtype=bool)
    seen[0] = True
    queue = deque([0])
    while queue:
        a = queue.popleft()
        for b, k, forward in adjacency[a]:
            if not seen[b]:
                R[b] = R[a] @ (R_rel[k] if forward else R_rel[k].T)
                seen[b] = True
                queue.append(b)
    return R
