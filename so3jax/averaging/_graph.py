"""View graphs: file loaders (g2o, EDGE3), synthetic graphs, and structure in jnp.

Convention (g2o / gtsam between factors): R_i is body-to-world and the measurement of
edge k = (i, j) is R_rel[k] ≈ R_i^T R_j.
"""

from __future__ import annotations

import os
from collections import deque
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

import so3jax as so3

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


# ---------------------------------------------------------------------------
# Synthetic graphs
# ---------------------------------------------------------------------------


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


# ---------------------------------------------------------------------------
# Files: g2o and EDGE3 pose graphs
# ---------------------------------------------------------------------------


class PoseGraph(NamedTuple):
    """A pose graph read from a file: edge k joins nodes edges[k] = (i, j).

    ``R_rel[k]`` ≈ R_i^T R_j and ``t_rel[k]`` the translation of the measurement
    T_i^-1 T_j; ``node_ids`` the file's ids of the n nodes (index -> id);
    ``R_nodes`` the vertices' rotations (n, 3, 3), or None if the file has none.
    """

    edges: np.ndarray
    R_rel: np.ndarray
    t_rel: np.ndarray
    num_nodes: int
    node_ids: np.ndarray
    R_nodes: np.ndarray | None


def ypr_to_matrix(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """EDGE3/VERTEX3 angles (gtsam's ``Rot3::Ypr``): R = Rz(yaw) Ry(pitch) Rx(roll).

    Examples:
        >>> print(averaging.ypr_to_matrix(0.0, 0.0, np.pi / 2).round(6))
        [[ 0. -1.  0.]
         [ 1.  0.  0.]
         [ 0.  0.  1.]]
    """
    R = so3.compose(so3.rz(yaw), so3.compose(so3.ry(pitch), so3.rx(roll)))
    return np.asarray(R)


# tag: (names of the fields after the tag, kind); further fields (information) are ignored.
_FORMATS = {
    "VERTEX_SE3:QUAT": (("id", "x", "y", "z", "qx", "qy", "qz", "qw"), "vertex_quat"),
    "EDGE_SE3:QUAT": (("i", "j", "x", "y", "z", "qx", "qy", "qz", "qw"), "edge_quat"),
    "VERTEX3": (("id", "x", "y", "z", "roll", "pitch", "yaw"), "vertex_ypr"),
    "EDGE3": (("i", "j", "x", "y", "z", "roll", "pitch", "yaw"), "edge_ypr"),
}
_IGNORED = {"FIX"}
# A quaternion whose norm is this far from 1 is not a rotation written with rounding.
_QUAT_NORM_TOLERANCE = 1e-3
# Node ids are kept as int64.
_MAX_ID = 2**62


def _parse_line(where: str, fields: list[str], line: str) -> tuple[str, list[int], np.ndarray]:
    tag = fields[0]
    if tag not in _FORMATS:
        raise ValueError(f"{where}: unknown tag {tag!r} (expected one of {', '.join(_FORMATS)})")
    names, kind = _FORMATS[tag]
    count = len(names)
    if len(fields) - 1 < count:
        raise ValueError(
            f"{where}: {tag} needs {count} fields ({' '.join(names)}), got {len(fields) - 1}: "
            f"{line.strip()!r}"
        )
    n_ids = 1 if kind.startswith("vertex") else 2
    ids: list[int] = []
    vals = np.empty(count - n_ids)
    for k, (name, text) in enumerate(zip(names, fields[1 : 1 + count], strict=True)):
        field = f"{tag} field {k + 1} ({name})"
        if k < n_ids:
            try:
                ids.append(int(text))
            except ValueError:
                raise ValueError(f"{where}: {field} is not an integer node id: {text!r}") from None
            if not 0 <= ids[-1] < _MAX_ID:
                raise ValueError(f"{where}: {field} is a node id outside [0, 2^62): {text}")
            continue
        try:
            vals[k - n_ids] = float(text)
        except ValueError:
            raise ValueError(f"{where}: {field} is not a number: {text!r}") from None
        if not np.isfinite(vals[k - n_ids]):
            raise ValueError(f"{where}: {field} is not finite: {text!r}")
    if kind.endswith("quat"):
        q = vals[3:7]
        top = np.max(np.abs(q))
        norm = top * np.linalg.norm(q / top) if top > 0 else 0.0  # no underflow
        if abs(norm - 1) > _QUAT_NORM_TOLERANCE:
            raise ValueError(
                f"{where}: {tag} fields {n_ids + 4} to {n_ids + 7} (qx qy qz qw) are a "
                f"quaternion of norm {norm:.3g}, not a rotation (expected 1 to within "
                f"{_QUAT_NORM_TOLERANCE})"
            )
    return kind, ids, vals


def _xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    return np.asarray(so3.quat.to_matrix(so3.quat.normalize(so3.quat.from_xyzw(q))))


def load_pose_graph(path: str | os.PathLike) -> PoseGraph:
    """Read a 3D pose graph: g2o ``VERTEX_SE3:QUAT``/``EDGE_SE3:QUAT`` or ``VERTEX3``/``EDGE3``.

    Lines: ``EDGE_SE3:QUAT i j x y z qx qy qz qw [21 information entries]``,
    ``VERTEX_SE3:QUAT id x y z qx qy qz qw``, ``EDGE3 i j x y z roll pitch yaw [21]``,
    ``VERTEX3 id x y z roll pitch yaw``; the EDGE3 angles give
    R = Rz(yaw) Ry(pitch) Rx(roll) (gtsam's ``Rot3::Ypr``). Edges measure T_i^-1 T_j.
    Blank lines, ``#`` comments and ``FIX`` lines are skipped. Node ids are mapped to
    indices 0..n-1 in increasing id order.

    Raises:
        ValueError: naming the file, the line and the field (by number and name):
            an unknown tag, a short line, a field that is not a number (an id that
            is not an integer), a non-finite value, a node id outside [0, 2^62), a
            quaternion whose norm is not 1 (to 1e-3: a zero or denormal one
            included), text that is not UTF-8 (with the byte); or a file without
            edges.

    Examples:
        >>> import os, tempfile
        >>> path = os.path.join(tempfile.mkdtemp(), "two.g2o")
        >>> _ = open(path, "w").write("EDGE_SE3:QUAT 4 7 1 0 0 0 0 0.7071068 0.7071068\\n")
        >>> graph = averaging.load_pose_graph(path)
        >>> print(graph.num_nodes, graph.node_ids, graph.edges)
        2 [4 7] [[0 1]]
    """
    vertices: dict[int, tuple[str, np.ndarray]] = {}
    edge_ids, edge_vals, edge_kinds = [], [], []
    with open(path, "rb") as f:
        raw_lines = f.read().splitlines()
    for lineno, raw in enumerate(raw_lines, start=1):
        try:
            line = raw.decode("utf-8")
        except UnicodeDecodeError as err:
            raise ValueError(
                f"{path}:{lineno}: not UTF-8 text ({err.reason} at byte {err.start + 1} of "
                "the line)"
            ) from None
        fields = line.split()
        if not fields or fields[0].startswith("#") or fields[0] in _IGNORED:
            continue
        kind, ids, vals = _parse_line(f"{path}:{lineno}", fields, line)
        if kind.startswith("vertex"):
            vertices[ids[0]] = (kind, vals)
        else:
            edge_ids.append(ids)
            edge_vals.append(vals)
            edge_kinds.append(kind)
    if not edge_ids:
        raise ValueError(f"{path}: no edges (EDGE_SE3:QUAT or EDGE3 lines) found")
    ids = np.array(edge_ids, dtype=np.int64)
    node_ids = np.union1d(np.unique(ids), np.array(sorted(vertices), dtype=np.int64))
    edges = np.searchsorted(node_ids, ids)
    vals = np.stack(edge_vals)
    quat = np.array(edge_kinds) == "edge_quat"
    R_rel = np.empty((len(vals), 3, 3))
    if quat.any():
        R_rel[quat] = _xyzw_to_matrix(vals[quat, 3:7])
    if (~quat).any():
        v = vals[~quat]
        R_rel[~quat] = ypr_to_matrix(v[:, 3], v[:, 4], v[:, 5])
    R_nodes = None
    if vertices:
        R_nodes = np.tile(np.eye(3), (len(node_ids), 1, 1))
        for vid, (kind, vv) in vertices.items():
            k = np.searchsorted(node_ids, vid)
            if kind == "vertex_quat":
                R_nodes[k] = _xyzw_to_matrix(vv[3:7])
            else:
                R_nodes[k] = ypr_to_matrix(vv[3], vv[4], vv[5])
    return PoseGraph(edges, R_rel, vals[:, :3], len(node_ids), node_ids, R_nodes)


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
