"""so3jax: pure-function JAX library for 3D rotations.

Arrays in, arrays out; every function works eagerly and under jit, vmap and grad,
and broadcasts over leading batch axes. Matrices are (..., 3, 3), rotation vectors
(..., 3), quaternions (..., 4) scalar first (w, x, y, z).
"""

from . import euler as euler
from . import mrp as mrp
from . import quat as quat
from ._align import align_vectors as align_vectors
from ._align import align_vectors_rmsd as align_vectors_rmsd
from ._align import umeyama as umeyama
from ._groups import rotation_group as rotation_group
from ._interop import from_jaxlie as from_jaxlie
from ._interop import from_scipy as from_scipy
from ._interop import to_jaxlie as to_jaxlie
from ._interop import to_scipy as to_scipy
from ._interp import keyframe_slerp as keyframe_slerp
from ._interp import rotation_spline as rotation_spline
from ._mean import chordal_mean as chordal_mean
from ._mean import geodesic_mean as geodesic_mean
from ._mean import geodesic_median as geodesic_median
from ._reduce import reduce as reduce
from ._sixd import from_6d as from_6d
from ._sixd import to_6d as to_6d
from ._skew import hat as hat
from ._skew import vee as vee
from ._so3 import adjoint as adjoint
from ._so3 import apply as apply
from ._so3 import between as between
from ._so3 import compose as compose
from ._so3 import distance as distance
from ._so3 import exp as exp
from ._so3 import identity as identity
from ._so3 import inverse as inverse
from ._so3 import lminus as lminus
from ._so3 import log as log
from ._so3 import lplus as lplus
from ._so3 import rminus as rminus
from ._so3 import rplus as rplus
from ._so3 import slerp as slerp
from ._so3_build import from_axis_angle as from_axis_angle
from ._so3_build import is_rotation as is_rotation
from ._so3_build import project as project
from ._so3_build import random as random
from ._so3_build import rx as rx
from ._so3_build import ry as ry
from ._so3_build import rz as rz
from ._so3_build import to_axis_angle as to_axis_angle
from ._so3_jacobians import apply_jacobian as apply_jacobian
from ._so3_jacobians import left_jacobian as left_jacobian
from ._so3_jacobians import left_jacobian_inverse as left_jacobian_inverse
from ._so3_jacobians import right_jacobian as right_jacobian
from ._so3_jacobians import right_jacobian_inverse as right_jacobian_inverse

__version__ = "0.1.0"
