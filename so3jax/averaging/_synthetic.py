"""Synthetic view graphs with ground truth: random geometric graphs and SfM-like graphs.

Convention as in ``_graph``: the measurement of edge (i, j) is R_rel ≈ R_i^T R_j.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

import so3jax as so3


def _haar(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return np.asarray(so3.quat.to_matrix(q / np.linalg.norm(q, axis=-1, keepdims=True)))


class SyntheticGraph(NamedTuple):
    """A graph with known rotations (NumPy, float64): edges (m, 2), R_rel (m, 3, 3) with
    R_rel[k] ≈ R_i^T R_j, R_true (n, 3, 3), outlier (m,) bool."""

    edges: np.ndarray
    R_rel: np.ndarray
    R_true: np.ndarray
    outlier: np.ndarray


def synthetic_graph(
    num_nodes: int,
    degree: float = 6.0,
    noise_deg: float = 5.0,
    outlier_fraction: float = 0.0,
    seed: int = 0,
) -> SyntheticGraph:
    """A random graph with known rotations, noisy measurements and outliers.

    Nodes: Haar-random rotations. Edges: a chain (i, i + 1) plus uniformly random pairs,
    ``degree * n / 2`` edges in all. Measurements R_i^T R_j exp(e), e ~ N(0, s^2 I_3),
    s = noise_deg / sqrt(3) (the rms noise angle is noise_deg); exactly
    round(outlier_fraction m) edges (the chain included) replaced by Haar-random
    rotations.

    Examples:
        >>> g = averaging.synthetic_graph(20, degree=4, seed=1)
        >>> print(g.edges.shape, g.R_rel.shape, g.R_true.shape)
        (40, 2) (40, 3, 3) (20, 3, 3)
    """
    rng = np.random.default_rng(seed)
    R_true = _haar(rng, num_nodes)
    m = max(int(degree * num_nodes / 2), num_nodes - 1)
    chain = np.stack([np.arange(num_nodes - 1), np.arange(1, num_nodes)], axis=1)
    extra = rng.integers(0, num_nodes, size=(2 * (m - len(chain)) + 16, 2))
    extra = extra[extra[:, 0] != extra[:, 1]][: m - len(chain)]
    edges = np.concatenate([chain, extra]).astype(np.int64)
    return _measure(rng, edges, R_true, noise_deg, outlier_fraction)


def _largest_component(edges: np.ndarray, n: int) -> np.ndarray:
    """Indices of the nodes of the largest connected component: min-label propagation with
    pointer jumping, as ``component_labels``, in NumPy."""
    labels = np.arange(n)
    i, j = edges[:, 0], edges[:, 1]
    while True:
        low = np.minimum(labels[i], labels[j])
        new = labels.copy()
        np.minimum.at(new, i, low)
        np.minimum.at(new, j, low)
        new = new[new]
        if np.array_equal(new, labels):
            break
        labels = new
    counts = np.bincount(labels, minlength=n)
    return np.flatnonzero(labels == np.argmax(counts))


def random_geometric_graph(
    num_nodes: int,
    degree: float = 10.0,
    noise_deg: float = 5.0,
    outlier_fraction: float = 0.0,
    seed: int = 0,
) -> SyntheticGraph:
    """A random geometric graph: nodes uniform in the unit square, edges between nodes
    closer than r, with n pi r^2 = degree; its largest connected component is kept.
    Nodes near the border have fewer neighbours, so the mean degree is a little lower.

    Unlike ``synthetic_graph``'s random pairs (an expander, a few hops across), these
    graphs are local like the view graphs of a scene walked through: about
    sqrt(2 n pi / degree) hops across, so their Laplacians are ill-conditioned. Rotations,
    noise (rms angle ``noise_deg``) and Haar-random outliers as in ``synthetic_graph``.

    Examples:
        >>> g = averaging.random_geometric_graph(200, degree=10, seed=0)
        >>> print(g.R_true.shape[0] <= 200, 8 < 2 * len(g.edges) / g.R_true.shape[0] < 10)
        True True
    """
    rng = np.random.default_rng(seed)
    xy = rng.uniform(size=(num_nodes, 2))
    radius = np.sqrt(degree / (num_nodes * np.pi))
    # Pairs within the radius, by grid cells of side radius (neighbouring cells only).
    cells = np.floor(xy / radius).astype(np.int64)
    side = int(cells.max()) + 2
    key = cells[:, 0] * side + cells[:, 1]
    order = np.argsort(key, kind="stable")
    sorted_keys = key[order]
    pairs = []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            target = (cells[:, 0] + dx) * side + cells[:, 1] + dy
            lo = np.searchsorted(sorted_keys, target, "left")
            hi = np.searchsorted(sorted_keys, target, "right")
            counts = hi - lo
            src = np.repeat(np.arange(num_nodes), counts)
            offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
            dst = order[np.repeat(lo, counts) + offsets]
            keep = (src < dst) & (np.sum((xy[src] - xy[dst]) ** 2, axis=1) < radius**2)
            pairs.append(np.stack([src[keep], dst[keep]], axis=1))
    edges = np.concatenate(pairs)
    nodes = _largest_component(edges, num_nodes)
    index = np.full(num_nodes, -1)
    index[nodes] = np.arange(len(nodes))
    edges = index[edges]
    edges = edges[(edges >= 0).all(axis=1)]
    R_true = _haar(rng, len(nodes))
    return _measure(rng, edges, R_true, noise_deg, outlier_fraction)


def _look_at(position: np.ndarray, target: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Camera-to-world rotations whose optical (z) axis points from position to target,
    y axis towards -Z of the world (down in the image), then rolled about z."""
    z = target - position
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    x = np.cross(np.broadcast_to([0.0, 0.0, -1.0], z.shape), z)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    R = np.stack([x, np.cross(z, x), z], axis=-1)
    return R @ np.asarray(so3.rz(roll))


def _pairs_within(t: np.ndarray, shift: float, width: float) -> np.ndarray:
    """Pairs (a, b), a != b, with t[b] - t[a] - shift in [-width, width] (t sorted)."""
    lo = np.searchsorted(t, t + shift - width, "left")
    hi = np.searchsorted(t, t + shift + width, "right")
    counts = hi - lo
    a = np.repeat(np.arange(len(t)), counts)
    b = (
        np.repeat(lo, counts)
        + np.arange(counts.sum())
        - np.repeat(np.cumsum(counts) - counts, counts)
    )
    return np.stack([a, b], axis=1)[a < b]


def synthetic_view_graph(
    num_cameras: int,
    degree: float = 12.0,
    burst: int = 3,
    noise_deg: float = 3.0,
    outlier_fraction: float = 0.2,
    flip_share: float = 0.5,
    loop_closures: float = 0.05,
    seed: int = 0,
) -> SyntheticGraph:
    """A structure-from-motion-like view graph: cameras circling a tall object on a helix,
    with outliers of the kinds image matching makes.

    The cameras come in bursts of ``burst`` shots from nearly one viewpoint (each burst a
    clique of matches), 5 degrees apart around the object, and look horizontally at its
    axis. Two cameras match when they are close enough around the object that each has
    about ``degree`` matches on its turn of the helix; a share ``loop_closures`` of the
    pairs as close on the turns above and below match too. A long band of overlapping
    views, its two ends thousands of hops apart on the path and a few loops apart. Noise
    as in ``synthetic_graph`` (rms ``noise_deg``); of the outlier edges, a share
    ``flip_share`` is the true relative rotation turned by 180 degrees about the camera's
    vertical axis (the confusion a symmetric object causes), the rest Haar-random.

    Returns:
        A ``SyntheticGraph`` (``R_true``: camera-to-world rotations).

    Examples:
        >>> g = averaging.synthetic_view_graph(600, degree=12, seed=0)
        >>> print(g.R_true.shape, 11 <= 2 * len(g.edges) / 600 <= 16)
        (600, 3, 3) True
    """
    rng = np.random.default_rng(seed)
    spacing = np.deg2rad(5.0)
    # Bursts jitter by 0.2 spacings: half a spacing more keeps about degree in the window.
    window = spacing * (max(degree - (burst - 1), 1) / (2 * burst) + 0.5)
    bursts = -(-num_cameras // burst)
    t = spacing * (np.arange(bursts) + 0.2 * rng.uniform(-1, 1, bursts))
    t = np.repeat(t, burst)[:num_cameras] + np.deg2rad(0.1) * rng.normal(size=num_cameras)
    t = np.sort(t)
    height = t / (2 * np.pi)  # one unit per turn
    position = np.stack([3 * np.cos(t), 3 * np.sin(t), height], axis=1)
    target = np.stack([np.zeros_like(t), np.zeros_like(t), height], axis=1)
    R_true = _look_at(position, target, np.deg2rad(3.0) * rng.normal(size=num_cameras))
    closures = _pairs_within(t, 2 * np.pi, window)
    closures = closures[rng.uniform(size=len(closures)) < loop_closures]
    edges = np.concatenate([_pairs_within(t, 0.0, window), closures])
    graph = _measure(rng, edges, R_true, noise_deg, outlier_fraction)
    flips = np.flatnonzero(graph.outlier & (rng.uniform(size=len(edges)) < flip_share))
    if flips.size:
        a, b = edges[flips, 0], edges[flips, 1]
        clean = np.swapaxes(R_true[a], -1, -2) @ R_true[b]
        graph.R_rel[flips] = clean @ np.diag([-1.0, 1.0, -1.0])  # 180 deg about camera y
    return graph


def _measure(
    rng: np.random.Generator,
    edges: np.ndarray,
    R_true: np.ndarray,
    noise_deg: float,
    outlier_fraction: float,
) -> SyntheticGraph:
    i, j = edges[:, 0], edges[:, 1]
    R_rel = np.swapaxes(R_true[i], -1, -2) @ R_true[j]
    if noise_deg > 0:
        e = rng.normal(scale=np.deg2rad(noise_deg) / np.sqrt(3), size=(len(edges), 3))
        R_rel = R_rel @ np.asarray(so3.exp(e))
    outlier = np.zeros(len(edges), dtype=bool)
    outlier[rng.permutation(len(edges))[: round(outlier_fraction * len(edges))]] = True
    if outlier.any():
        R_rel[outlier] = _haar(rng, int(outlier.sum()))
    return SyntheticGraph(edges, R_rel, R_true, outlier)
