"""Euler angles, all 12 axis sequences, intrinsic (uppercase) or extrinsic (lowercase), and
Davenport angles about any three axes with the middle one orthogonal to the others."""

from ._davenport import from_matrix_davenport as from_matrix_davenport
from ._davenport import is_gimbal_locked_davenport as is_gimbal_locked_davenport
from ._davenport import to_matrix_davenport as to_matrix_davenport
from ._euler import from_matrix as from_matrix
from ._euler import is_gimbal_locked as is_gimbal_locked
from ._euler import to_matrix as to_matrix
