"""Euler angles, all 12 axis sequences, intrinsic (uppercase) or extrinsic (lowercase)."""

from ._euler import (
    from_matrix as from_matrix,
    is_gimbal_locked as is_gimbal_locked,
    to_matrix as to_matrix,
)
