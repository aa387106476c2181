"""Quaternions, scalar first: q = (w, x, y, z) = w + xi + yj + zk, shape (..., 4)."""

from ._quat import (
    from_matrix as from_matrix,
    from_rotvec as from_rotvec,
    random as random,
    to_matrix as to_matrix,
    to_rotvec as to_rotvec,
)
