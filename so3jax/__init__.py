"""so3jax: pure-function JAX library for 3D rotations.

Arrays in, arrays out; every function works eagerly and under jit, vmap and grad,
and broadcasts over leading batch axes. Matrices are (..., 3, 3), rotation vectors
(..., 3), quaternions (..., 4) scalar first (w, x, y, z).
"""

from . import quat as quat
from ._skew import hat as hat, vee as vee
from ._so3 import (
    adjoint as adjoint,
    apply as apply,
    apply_jacobian as apply_jacobian,
    between as between,
    compose as compose,
    distance as distance,
    exp as exp,
    from_axis_angle as from_axis_angle,
    identity as identity,
    inverse as inverse,
    is_rotation as is_rotation,
    left_jacobian as left_jacobian,
    left_jacobian_inverse as left_jacobian_inverse,
    lminus as lminus,
    log as log,
    lplus as lplus,
    project as project,
    random as random,
    right_jacobian as right_jacobian,
    right_jacobian_inverse as right_jacobian_inverse,
    rminus as rminus,
    rplus as rplus,
    rx as rx,
    ry as ry,
    rz as rz,
    slerp as slerp,
    to_axis_angle as to_axis_angle,
)

from ._align import (
    align_vectors as align_vectors,
    align_vectors_rmsd as align_vectors_rmsd,
    umeyama as umeyama,
)
from ._mean import (
    chordal_mean as chordal_mean,
    geodesic_mean as geodesic_mean,
    geodesic_median as geodesic_median,
)

__version__ = "0.1.0"
from . import euler as euler
from ._interop import from_jaxlie as from_jaxlie
from ._interop import from_scipy as from_scipy
from ._interop import to_jaxlie as to_jaxlie
from ._interop import to_scipy as to_scipy
from ._sixd import from_6d as from_6d
from ._sixd import to_6d as to_6d
