r"""SO(3) and so(3) on rotation matrices: exp, log, Jacobians, group operations.

Conventions: active rotations acting on column vectors (``apply(R, v) = R @ v``);
rotation vectors w = theta n in radians; right perturbation is the default of
``rplus``/``rminus``, the left one has its own names. Jacobians follow Solà et al.,
"A micro Lie theory for state estimation in robotics", arXiv:1812.01537 (2018).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike, DTypeLike

from ._coeffs import (
    jacobian_inverse_coeff,
    sin_remainder_over_cube,
    versine_over_sq,
)
from ._numerics import (
    broadcast_batch,
    default_float,
    prepare,
    safe_sqrt,
)
from ._quat_raw import (
    from_matrix_unnormalized_raw,
    to_rotvec_raw,
)
from ._trig import atan2, sinc_cos
from ._typing import Float, Real

# ---------------------------------------------------------------------------
# Raw kernels shared with other modules (prepared inputs, no checks)
# ---------------------------------------------------------------------------


def matmul_raw(A: Array, B: Array) -> Array:
    """Batched 3x3 products with explicit broadcasting of the leading axes."""
    A, B = broadcast_batch((A, 2), (B, 2))
    return jnp.einsum("...ij,...jk->...ik", A, B)


def transpose(R: Array) -> Array:
    return jnp.swapaxes(R, -1, -2)


def matvec_raw(R: Array, v: Array) -> Array:
    R, v = broadcast_batch((R, 2), (v, 1))
    return jnp.einsum("...ij,...j->...i", R, v)


def exp_raw(w: Array) -> Array:
    """Rodrigues: cos t I + (sin t / t) [w]x + ((1 - cos t) / t^2) w w^T.

    From one sine and cosine of the half angle h = t / 2 (polynomials in h^2, see
    ``_trig``): sin t / t = (sin h / h) cos h, (1 - cos t) / t^2 = (sin h / h)^2 / 2.
    """
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    theta_sq = x * x + y * y + z * z
    s, ch = sinc_cos(0.25 * theta_sq)
    a = s * ch
    b = 0.5 * s * s
    c = 1.0 - b * theta_sq
    bx, by, bz = b * x, b * y, b * z
    ax, ay, az = a * x, a * y, a * z
    bxy, bxz, byz = bx * y, bx * z, by * z
    return jnp.stack(
        [
            jnp.stack([c + bx * x, bxy - az, bxz + ay], axis=-1),
            jnp.stack([bxy + az, c + by * y, byz - ax], axis=-1),
            jnp.stack([bxz - ay, byz + ax, c + bz * z], axis=-1),
        ],
        axis=-2,
    )


def log_raw(R: Array) -> Array:
    """Via the branchless matrix -> quaternion map, then 2 atan2(|v|, w) v / |v|.

    The component-wise quaternion, left unnormalised (the rotation vector is blind to
    its scale), lets XLA fuse the whole map into few loops.
    """
    return to_rotvec_raw(from_matrix_unnormalized_raw(R))


def _jacobian(w: Array, c1: Array, c2: Array) -> Array:
    """I + c1 [w]x + c2 [w]x^2, written out with [w]x^2 = w w^T - |w|^2 I."""
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    xx, yy, zz = c2 * x * x, c2 * y * y, c2 * z * z
    xy, xz, yz = c2 * x * y, c2 * x * z, c2 * y * z
    ax, ay, az = c1 * x, c1 * y, c1 * z
    return jnp.stack(
        [
            jnp.stack([1.0 - yy - zz, xy - az, xz + ay], axis=-1),
            jnp.stack([xy + az, 1.0 - xx - zz, yz - ax], axis=-1),
            jnp.stack([xz - ay, yz + ax, 1.0 - xx - yy], axis=-1),
        ],
        axis=-2,
    )


def right_jacobian_raw(w: Array) -> Array:
    theta_sq = jnp.sum(w * w, axis=-1)
    return _jacobian(w, -versine_over_sq(theta_sq), sin_remainder_over_cube(theta_sq))


def right_jacobian_inverse_raw(w: Array) -> Array:
    theta_sq = jnp.sum(w * w, axis=-1)
    return _jacobian(w, jnp.full_like(theta_sq, 0.5), jacobian_inverse_coeff(theta_sq))


# ---------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------


def exp(w: Real[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    r"""Exponential map so(3) -> SO(3) (Rodrigues' formula).

    exp([w]x) = I + sin(t)/t [w]x + (1 - cos t)/t^2 [w]x^2, t = |w|; written
    cos t I + sin(t)/t [w]x + (1 - cos t)/t^2 w w^T with 1 - cos t = 2 sin^2(t/2).
    Smooth at w = 0 (Taylor branches), all derivatives finite.

    Args:
        w: rotation vectors theta n, radians, shape (..., 3).

    Returns:
        Rotation matrices, shape (..., 3, 3).

    References:
        Solà et al. 2018, arXiv:1812.01537, Eq. (77).

    Examples:
        >>> R = so3.exp(jnp.array([0.0, 0.0, jnp.pi / 2]))  # 90 degrees about z
        >>> print(R.round(4))
        [[ 0. -1.  0.]
         [ 1.  0.  0.]
         [ 0.  0.  1.]]
    """
    (w,), dtype = prepare("exp", ("w", w, (3,)))
    return exp_raw(w).astype(dtype)


def log(R: Real[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch 3"]:
    r"""Logarithm map SO(3) -> so(3), as a rotation vector with norm in [0, pi].

    Computes vee(logm(R)). The rotation is converted to a unit quaternion (w, v) by the
    branchless Shepperd/Markley method, then theta = 2 atan2(|v|, |w|) and
    log(R) = theta v / |v|. No arccos of the trace: accurate to a few ulp on all of
    [0, pi] in float32, including near pi, with finite derivatives at 0 and pi.
    At exactly pi the sign of the result is the one with w >= 0 in the quaternion.
    Non-rotations as in ``quat.from_matrix``: blind to a positive scale, within about
    |E| of the nearest rotation for a slightly non-orthogonal R + E, NaN for det R <= 0.

    Args:
        R: rotation matrices, shape (..., 3, 3).

    Returns:
        Rotation vectors, shape (..., 3).

    References:
        Solà et al. 2018, arXiv:1812.01537, Eq. (78); Markley 2008.

    Examples:
        >>> print(so3.log(so3.rz(0.5)).round(4))
        [0.  0.  0.5]

        The gradient is finite at the identity (log(exp(w)) = w, so it is all ones):

        >>> print(jax.grad(lambda w: so3.log(so3.exp(w)).sum())(jnp.zeros(3)))
        [1. 1. 1.]
    """
    (R,), dtype = prepare("log", ("R", R, (3, 3)))
    return log_raw(R).astype(dtype)


def identity(
    shape: Sequence[int] = (), dtype: DTypeLike | None = None
) -> Float[Array, "*batch 3 3"]:
    """Identity rotations, shape (*shape, 3, 3), of ``dtype`` (default: JAX's default float).

    Examples:
        >>> so3.identity((2,)).shape
        (2, 3, 3)
    """
    dtype = jnp.dtype(dtype) if dtype is not None else default_float()
    return jnp.broadcast_to(jnp.eye(3, dtype=dtype), (*tuple(shape), 3, 3))


def inverse(R: Real[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch 3 3"]:
    """Inverse rotation R^-1 = R^T, shape (..., 3, 3).

    Examples:
        >>> R = so3.rx(0.3)
        >>> print(so3.compose(so3.inverse(R), R).round(4))
        [[1. 0. 0.]
         [0. 1. 0.]
         [0. 0. 1.]]
    """
    (R,), dtype = prepare("inverse", ("R", R, (3, 3)))
    return transpose(R).astype(dtype)


def compose(
    R1: Real[ArrayLike, "*#batch 3 3"], R2: Real[ArrayLike, "*#batch 3 3"]
) -> Float[Array, "*#batch 3 3"]:
    """Composition R1 @ R2 (apply R2 first), broadcasting the leading axes.

    Args:
        R1, R2: rotation matrices, shapes (..., 3, 3) that broadcast.

    Returns:
        R1 R2, shape (broadcast(...), 3, 3).

    Examples:
        >>> R = so3.compose(so3.rz(0.2), so3.rz(0.3))
        >>> print(so3.log(R).round(4))
        [0.  0.  0.5]
    """
    (R1, R2), dtype = prepare("compose", ("R1", R1, (3, 3)), ("R2", R2, (3, 3)))
    return matmul_raw(R1, R2).astype(dtype)


def apply(
    R: Real[ArrayLike, "*#batch 3 3"], v: Real[ArrayLike, "*#batch 3"]
) -> Float[Array, "*#batch 3"]:
    """Rotate vectors: R @ v (active rotation of column vectors).

    Args:
        R: rotation matrices, shape (..., 3, 3).
        v: vectors, shape (..., 3); leading axes broadcast with R's.

    Returns:
        R v, shape (broadcast(...), 3).

    Examples:
        >>> print(so3.apply(so3.rz(jnp.pi / 2), jnp.array([1.0, 0.0, 0.0])).round(4))
        [0. 1. 0.]
    """
    (R, v), dtype = prepare("apply", ("R", R, (3, 3)), ("v", v, (3,)))
    return matvec_raw(R, v).astype(dtype)


def between(
    R1: Real[ArrayLike, "*#batch 3 3"], R2: Real[ArrayLike, "*#batch 3 3"]
) -> Float[Array, "*#batch 3 3"]:
    """Relative rotation R1^T R2 (so that R1 @ between(R1, R2) = R2), shape (..., 3, 3).

    Examples:
        >>> print(so3.log(so3.between(so3.rz(0.2), so3.rz(0.5))).round(4))
        [0.  0.  0.3]
    """
    (R1, R2), dtype = prepare("between", ("R1", R1, (3, 3)), ("R2", R2, (3, 3)))
    return matmul_raw(transpose(R1), R2).astype(dtype)


def adjoint(R: Real[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch 3 3"]:
    r"""Adjoint matrix of SO(3): Ad_R = R, since R [w]x R^T = [R w]x.

    Moves a tangent vector from the right to the left: R exp(w) = exp(Ad_R w) R.

    Args:
        R: rotation matrices, shape (..., 3, 3).

    Returns:
        Ad_R, shape (..., 3, 3).

    References:
        Solà et al. 2018, arXiv:1812.01537, Eq. (139).

    Examples:
        >>> R, w = so3.rx(0.4), jnp.array([0.1, 0.2, 0.3])
        >>> right = so3.compose(R, so3.exp(w))
        >>> left = so3.compose(so3.exp(so3.adjoint(R) @ w), R)
        >>> print(jnp.allclose(right, left, atol=1e-6))
        True
    """
    (R,), dtype = prepare("adjoint", ("R", R, (3, 3)))
    return R.astype(dtype)


def rplus(
    R: Real[ArrayLike, "*#batch 3 3"], d: Real[ArrayLike, "*#batch 3"]
) -> Float[Array, "*#batch 3 3"]:
    """Right plus: R exp(d), d in the local (body) frame. Shapes (..., 3, 3), (..., 3).

    Examples:
        >>> R, d = so3.rx(0.5), jnp.array([0.1, -0.2, 0.3])
        >>> print(so3.rminus(so3.rplus(R, d), R).round(4))
        [ 0.1 -0.2  0.3]
    """
    (R, d), dtype = prepare("rplus", ("R", R, (3, 3)), ("d", d, (3,)))
    return matmul_raw(R, exp_raw(d)).astype(dtype)


def rminus(
    R1: Real[ArrayLike, "*#batch 3 3"], R2: Real[ArrayLike, "*#batch 3 3"]
) -> Float[Array, "*#batch 3"]:
    """Right minus: log(R2^T R1), so that rplus(R2, rminus(R1, R2)) = R1. Shape (..., 3).

    Examples:
        >>> print(so3.rminus(so3.rz(0.5), so3.rz(0.2)).round(4))
        [0.  0.  0.3]
    """
    (R1, R2), dtype = prepare("rminus", ("R1", R1, (3, 3)), ("R2", R2, (3, 3)))
    return log_raw(matmul_raw(transpose(R2), R1)).astype(dtype)


def lplus(
    R: Real[ArrayLike, "*#batch 3 3"], d: Real[ArrayLike, "*#batch 3"]
) -> Float[Array, "*#batch 3 3"]:
    """Left plus: exp(d) R, d in the global (world) frame. Shapes (..., 3, 3), (..., 3).

    Examples:
        >>> R, d = so3.rx(0.5), jnp.array([0.1, -0.2, 0.3])
        >>> print(so3.lminus(so3.lplus(R, d), R).round(4))
        [ 0.1 -0.2  0.3]
    """
    (R, d), dtype = prepare("lplus", ("R", R, (3, 3)), ("d", d, (3,)))
    return matmul_raw(exp_raw(d), R).astype(dtype)


def lminus(
    R1: Real[ArrayLike, "*#batch 3 3"], R2: Real[ArrayLike, "*#batch 3 3"]
) -> Float[Array, "*#batch 3"]:
    """Left minus: log(R1 R2^T), so that lplus(R2, lminus(R1, R2)) = R1. Shape (..., 3).

    Examples:
        >>> R1, R2 = so3.rx(0.5), so3.ry(0.3)
        >>> print(jnp.allclose(so3.lplus(R2, so3.lminus(R1, R2)), R1, atol=1e-6))
        True
    """
    (R1, R2), dtype = prepare("lminus", ("R1", R1, (3, 3)), ("R2", R2, (3, 3)))
    return log_raw(matmul_raw(R1, transpose(R2))).astype(dtype)


def distance(
    R1: Real[ArrayLike, "*#batch 3 3"], R2: Real[ArrayLike, "*#batch 3 3"]
) -> Float[Array, "*#batch"]:
    r"""Geodesic distance: the angle of R1^T R2, in [0, pi].

    theta = atan2(|vee(A - A^T)|, tr A - 1) with A = R1^T R2 (twice sin theta and twice
    cos theta), from the 9 products that A's trace and skew part need: no arccos of a
    trace near 3, no branch, accurate for tiny angles and near pi. Its gradient at
    R1 = R2, where the angle is not differentiable, is 0.

    Args:
        R1, R2: rotation matrices, shapes (..., 3, 3) that broadcast.

    Returns:
        Angles in radians, shape (broadcast(...)).

    Examples:
        >>> print(so3.distance(so3.rx(0.1), so3.rx(0.4)).round(4))
        0.3
    """
    (R1, R2), dtype = prepare("distance", ("R1", R1, (3, 3)), ("R2", R2, (3, 3)))
    return distance_raw(R1, R2).astype(dtype)


def distance_raw(R1: Array, R2: Array) -> Array:
    R1, R2 = broadcast_batch((R1, 2), (R2, 2))

    def a(k: int, l: int) -> Array:  # (R1^T R2)_kl
        return sum(R1[..., i, k] * R2[..., i, l] for i in range(3))  # type: ignore[return-value]

    sx, sy, sz = a(2, 1) - a(1, 2), a(0, 2) - a(2, 0), a(1, 0) - a(0, 1)
    twice_sin = safe_sqrt(sx * sx + sy * sy + sz * sz)
    return atan2(twice_sin, a(0, 0) + a(1, 1) + a(2, 2) - 1.0)


def slerp(
    R1: Real[ArrayLike, "*#batch 3 3"],
    R2: Real[ArrayLike, "*#batch 3 3"],
    t: Real[ArrayLike, "*#batch"],
) -> Float[Array, "*#batch 3 3"]:
    r"""Geodesic interpolation R1 exp(t log(R1^T R2)).

    t = 0 gives R1, t = 1 gives R2, other t (also outside [0, 1]) extrapolate along
    the shortest geodesic. Consistent with ``quat.slerp`` of the corresponding
    quaternions.

    Args:
        R1, R2: rotation matrices, shapes (..., 3, 3).
        t: interpolation parameters, shape (...); broadcasts with the batch axes.

    Returns:
        Rotation matrices, shape (broadcast(...), 3, 3).

    Examples:
        >>> R = so3.slerp(so3.identity(), so3.rz(1.0), 0.25)
        >>> print(so3.log(R).round(4))
        [0.   0.   0.25]
    """
    (R1, R2, t), dtype = prepare("slerp", ("R1", R1, (3, 3)), ("R2", R2, (3, 3)), ("t", t, ()))
    w = log_raw(matmul_raw(transpose(R1), R2))
    w, t = broadcast_batch((w, 1), (t, 0))
    return matmul_raw(R1, exp_raw(t[..., None] * w)).astype(dtype)
