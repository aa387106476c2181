"""Modified Rodrigues parameters: p = n tan(theta / 4) = v / (1 + w), shape (..., 3)."""

from ._mrp import compose as compose
from ._mrp import from_matrix as from_matrix
from ._mrp import from_quat as from_quat
from ._mrp import from_rotvec as from_rotvec
from ._mrp import inverse as inverse
from ._mrp import shadow as shadow
from ._mrp import to_matrix as to_matrix
from ._mrp import to_quat as to_quat
from ._mrp import to_rotvec as to_rotvec
