"""Euler angles, all 12 axis sequences, intrinsic (uppercase) or extrinsic (lowercase)."""

from ._euler import from_matrix as from_matrix
from ._euler import is_gimbal_locked as is_gimbal_locked
from ._euler import to_matrix as to_matrix
