"""Quaternions, scalar first: q = (w, x, y, z) = w + xi + yj + zk, shape (..., 4)."""

from ._quat import apply as apply
from ._quat import conjugate as conjugate
from ._quat import distance as distance
from ._quat import exp as exp
from ._quat import identity as identity
from ._quat import inverse as inverse
from ._quat import log as log
from ._quat import multiply as multiply
from ._quat import norm as norm
from ._quat import normalize as normalize
from ._quat import random as random
from ._quat import slerp as slerp
from ._quat_convert import canonicalize as canonicalize
from ._quat_convert import from_matrix as from_matrix
from ._quat_convert import from_rotvec as from_rotvec
from ._quat_convert import from_xyzw as from_xyzw
from ._quat_convert import to_matrix as to_matrix
from ._quat_convert import to_rotvec as to_rotvec
from ._quat_convert import to_xyzw as to_xyzw
