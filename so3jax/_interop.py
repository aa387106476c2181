r"""Conversions to and from the peers: scipy ``Rotation`` and jaxlie ``SO3``.

Each peer is imported only when its function is called, so neither is a dependency.
Both conversions go through the unit quaternion, the representation both peers store:
scipy keeps it scalar last (x, y, z, w), jaxlie scalar first (w, x, y, z) like so3jax.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike, DTypeLike

from ._numerics import check_shape, default_float, prepare
from ._quat_raw import from_matrix_raw, to_matrix_raw
from ._typing import Float, Real

if TYPE_CHECKING:
    import jaxlie
    from scipy.spatial.transform import Rotation


def to_scipy(R: Real[ArrayLike, "*batch 3 3"]) -> Rotation:
    r"""Rotation matrices as a scipy ``Rotation`` (a host-side object, not traceable).

    The quaternion q = (w, x, y, z) of R (branchless Shepperd/Markley map, as in
    ``quat.from_matrix``) becomes ``Rotation.from_quat(q, scalar_first=True)``
    (scipy >= 1.14), so ``to_scipy(R).apply(v)`` equals ``apply(R, v)``. Batch axes
    are kept (more than one needs N-D ``Rotation`` support, as in scipy 1.17). scipy
    rejects NaN and zero-norm quaternions with its own ``ValueError``: a NaN matrix
    cannot become a ``Rotation``.

    Args:
        R: rotation matrices, shape (..., 3, 3); a concrete array (not a tracer).

    Returns:
        A ``scipy.spatial.transform.Rotation`` of shape (...) (a single rotation for
        shape (3, 3)), in float64.

    Examples:
        >>> rot = so3.to_scipy(so3.rz(0.5))
        >>> print(rot.as_rotvec().round(4))
        [0.  0.  0.5]
    """
    from scipy.spatial.transform import Rotation

    (R,), _ = prepare("to_scipy", ("R", R, (3, 3)))
    q = np.asarray(from_matrix_raw(R), dtype=np.float64)
    return Rotation.from_quat(q, scalar_first=True)


def from_scipy(rotation: Rotation, dtype: DTypeLike | None = None) -> Float[Array, "*batch 3 3"]:
    r"""A scipy ``Rotation`` as rotation matrices: the matrix of its quaternion.

    R = quat.to_matrix(q) with q = ``rotation.as_quat(scalar_first=True)``, so that
    ``apply(from_scipy(rot), v)`` equals ``rot.apply(v)``.

    Args:
        rotation: a ``scipy.spatial.transform.Rotation``, single or of shape (...).
        dtype: floating dtype of the result (default: JAX's default float).

    Returns:
        Rotation matrices, shape (..., 3, 3) ((3, 3) for a single rotation).

    Examples:
        >>> from scipy.spatial.transform import Rotation
        >>> R = so3.from_scipy(Rotation.from_euler("z", 90, degrees=True))
        >>> print(so3.apply(R, jnp.array([1.0, 0.0, 0.0])).round(4))
        [0. 1. 0.]
    """
    dtype = jnp.dtype(dtype) if dtype is not None else default_float()
    q = jnp.asarray(rotation.as_quat(scalar_first=True), dtype=dtype)
    check_shape("from_scipy", "rotation.as_quat()", q, (4,))
    return to_matrix_raw(q).astype(dtype)


def to_jaxlie(R: Real[ArrayLike, "*batch 3 3"]) -> jaxlie.SO3:
    r"""Rotation matrices as a jaxlie ``SO3`` (traceable: works under jit and vmap).

    jaxlie stores the unit quaternion scalar first, as so3jax does: the result is
    ``jaxlie.SO3(wxyz=quat.from_matrix(R))``, with batch axes (...).

    Args:
        R: rotation matrices, shape (..., 3, 3).

    Returns:
        A ``jaxlie.SO3`` whose ``wxyz`` has shape (..., 4) and R's floating dtype.

    Examples:
        >>> T = so3.to_jaxlie(so3.rx(jnp.pi / 2))
        >>> print(T.wxyz.round(4))
        [0.7071 0.7071 0.     0.    ]
    """
    import jaxlie

    (R,), dtype = prepare("to_jaxlie", ("R", R, (3, 3)))
    return jaxlie.SO3(wxyz=from_matrix_raw(R).astype(dtype))


def from_jaxlie(rotation: Any) -> Float[Array, "*batch 3 3"]:
    r"""A jaxlie ``SO3`` as rotation matrices (traceable).

    R = quat.to_matrix(rotation.wxyz): the rotation by q / |q|, so a slightly
    non-unit quaternion still gives an orthogonal matrix.

    Args:
        rotation: a ``jaxlie.SO3`` whose ``wxyz`` has shape (..., 4).

    Returns:
        Rotation matrices, shape (..., 3, 3), in the dtype of ``wxyz``.

    Examples:
        >>> import jaxlie
        >>> R = so3.from_jaxlie(jaxlie.SO3.from_z_radians(jnp.pi / 2))
        >>> print(R.round(4))
        [[ 0. -1.  0.]
         [ 1.  0.  0.]
         [ 0.  0.  1.]]
    """
    (q,), dtype = prepare("from_jaxlie", ("rotation.wxyz", rotation.wxyz, (4,)))
    return to_matrix_raw(q).astype(dtype)
