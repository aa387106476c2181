"""Pose-graph files: g2o (VERTEX_SE3:QUAT, EDGE_SE3:QUAT) and EDGE3/VERTEX3 (ypr).

Malformed lines raise a ``ValueError`` naming the file, the line and the field.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np

import so3jax as so3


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
