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
    check_shape,
    compute_dtype,
    default_atol,
    default_float,
    float_dtype,
    prepare,
    safe_divide,
    safe_norm,
    safe_sqrt,
)
from ._polar import project_raw as _project_raw
from ._quat import (
    from_matrix_fused_raw,
    from_matrix_unnormalized_raw,
    random_raw,
    to_matrix_raw,
    to_rotvec_raw,
)
from ._skew import hat_raw
from ._trig import atan2, sinc_cos
from ._typing import Bool, Float, Real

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


def right_jacobian(w: Real[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    r"""Right Jacobian of SO(3).

    exp(w + d) ≈ exp(w) exp(J_r(w) d) for small d;
    J_r = I - (1 - cos t)/t^2 [w]x + (t - sin t)/t^3 [w]x^2, t = |w|.

    Args:
        w: rotation vectors, radians, shape (..., 3).

    Returns:
        J_r, shape (..., 3, 3). Equals left_jacobian(-w) and left_jacobian(w)^T.

    References:
        Solà et al. 2018, arXiv:1812.01537, Eq. (143).

    Examples:
        >>> w, d = jnp.array([0.3, -0.2, 0.5]), jnp.array([1e-3, 2e-3, -1e-3])
        >>> lhs = so3.exp(w + d)
        >>> rhs = so3.compose(so3.exp(w), so3.exp(so3.right_jacobian(w) @ d))
        >>> print(bool(jnp.abs(lhs - rhs).max() < 1e-5))  # error O(|d|^2)
        True
    """
    (w,), dtype = prepare("right_jacobian", ("w", w, (3,)))
    return right_jacobian_raw(w).astype(dtype)


def left_jacobian(w: Real[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    r"""Left Jacobian of SO(3).

    exp(w + d) ≈ exp(J_l(w) d) exp(w) for small d;
    J_l = I + (1 - cos t)/t^2 [w]x + (t - sin t)/t^3 [w]x^2, t = |w|.
    It is also the V matrix of SE(3)'s exponential.

    Args:
        w: rotation vectors, radians, shape (..., 3).

    Returns:
        J_l, shape (..., 3, 3). Equals right_jacobian(-w).

    References:
        Solà et al. 2018, arXiv:1812.01537, Eq. (145).

    Examples:
        >>> w, d = jnp.array([0.3, -0.2, 0.5]), jnp.array([1e-3, 2e-3, -1e-3])
        >>> lhs = so3.exp(w + d)
        >>> rhs = so3.compose(so3.exp(so3.left_jacobian(w) @ d), so3.exp(w))
        >>> print(bool(jnp.abs(lhs - rhs).max() < 1e-5))  # error O(|d|^2)
        True
    """
    (w,), dtype = prepare("left_jacobian", ("w", w, (3,)))
    return right_jacobian_raw(-w).astype(dtype)


def right_jacobian_inverse(w: Real[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    r"""Inverse of the right Jacobian of SO(3).

    log(exp(w) exp(d)) ≈ w + J_r^-1(w) d for small d;
    J_r^-1 = I + [w]x / 2 + (1 - (t/2) cot(t/2)) / t^2 [w]x^2, t = |w|.
    Finite for t < 2 pi (log returns t <= pi).

    Args:
        w: rotation vectors, radians, shape (..., 3).

    Returns:
        J_r^-1, shape (..., 3, 3).

    References:
        Solà et al. 2018, arXiv:1812.01537, Eq. (144).

    Examples:
        >>> w = jnp.array([0.3, -0.2, 0.5])
        >>> print((so3.right_jacobian_inverse(w) @ so3.right_jacobian(w)).round(4))
        [[1. 0. 0.]
         [0. 1. 0.]
         [0. 0. 1.]]
    """
    (w,), dtype = prepare("right_jacobian_inverse", ("w", w, (3,)))
    return right_jacobian_inverse_raw(w).astype(dtype)


def left_jacobian_inverse(w: Real[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    r"""Inverse of the left Jacobian of SO(3).

    log(exp(d) exp(w)) ≈ w + J_l^-1(w) d for small d;
    J_l^-1 = I - [w]x / 2 + (1 - (t/2) cot(t/2)) / t^2 [w]x^2, t = |w|.

    Args:
        w: rotation vectors, radians, shape (..., 3).

    Returns:
        J_l^-1, shape (..., 3, 3). Equals right_jacobian_inverse(-w).

    References:
        Solà et al. 2018, arXiv:1812.01537, Eq. (146).

    Examples:
        >>> w = jnp.array([0.3, -0.2, 0.5])
        >>> print((so3.left_jacobian_inverse(w) @ so3.left_jacobian(w)).round(4))
        [[1. 0. 0.]
         [0. 1. 0.]
         [0. 0. 1.]]
    """
    (w,), dtype = prepare("left_jacobian_inverse", ("w", w, (3,)))
    return right_jacobian_inverse_raw(-w).astype(dtype)


def apply_jacobian(
    R: Real[ArrayLike, "*#batch 3 3"], v: Real[ArrayLike, "*#batch 3"]
) -> Float[Array, "*#batch 3 3"]:
    r"""The linearised rotation Jacobian: d/dd apply(lplus(R, d), v) at d = 0.

    exp(d) R v ≈ R v + d x (R v), so the Jacobian is -[R v]x. At R = I this is the
    seed lecture's d(R v)/dw = -[v]x.

    Args:
        R: rotation matrices, shape (..., 3, 3).
        v: vectors, shape (..., 3).

    Returns:
        -hat(R v), shape (broadcast(...), 3, 3).

    Examples:
        >>> print(so3.apply_jacobian(so3.identity(), jnp.array([1.0, 0.0, 0.0])))
        [[ 0.  0.  0.]
         [ 0.  0.  1.]
         [ 0. -1.  0.]]
    """
    (R, v), dtype = prepare("apply_jacobian", ("R", R, (3, 3)), ("v", v, (3,)))
    return (-hat_raw(matvec_raw(R, v))).astype(dtype)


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


def elementary_raw(axis: int, angle: Array) -> Array:
    """Counter-clockwise rotation by ``angle`` about coordinate axis ``axis``, (..., 3, 3)."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    one, zero = jnp.ones_like(angle), jnp.zeros_like(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    rows = [[zero, zero, zero] for _ in range(3)]
    rows[axis][axis] = one
    rows[i][i], rows[i][j] = c, -s
    rows[j][i], rows[j][j] = s, c
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def _axis_rotation(fn: str, a: ArrayLike, axis: int) -> Array:
    (a,), dtype = prepare(fn, ("angle", a, ()))
    return elementary_raw(axis, a).astype(dtype)


def rx(angle: Real[ArrayLike, "*batch"]) -> Float[Array, "*batch 3 3"]:
    """Counter-clockwise rotation about x: [[1, 0, 0], [0, c, -s], [0, s, c]], shape (..., 3, 3).

    Examples:
        >>> print(so3.rx(jnp.pi / 2).round(4))
        [[ 1.  0.  0.]
         [ 0.  0. -1.]
         [ 0.  1.  0.]]
    """
    return _axis_rotation("rx", angle, 0)


def ry(angle: Real[ArrayLike, "*batch"]) -> Float[Array, "*batch 3 3"]:
    """Counter-clockwise rotation about y: [[c, 0, s], [0, 1, 0], [-s, 0, c]], shape (..., 3, 3).

    Examples:
        >>> print(so3.ry(jnp.pi / 2).round(4))
        [[ 0.  0.  1.]
         [ 0.  1.  0.]
         [-1.  0.  0.]]
    """
    return _axis_rotation("ry", angle, 1)


def rz(angle: Real[ArrayLike, "*batch"]) -> Float[Array, "*batch 3 3"]:
    """Counter-clockwise rotation about z: [[c, -s, 0], [s, c, 0], [0, 0, 1]], shape (..., 3, 3).

    Examples:
        >>> print(so3.rz(jnp.pi / 2).round(4))
        [[ 0. -1.  0.]
         [ 1.  0.  0.]
         [ 0.  0.  1.]]
        >>> so3.rz(jnp.array([0.1, 0.2, 0.3])).shape
        (3, 3, 3)
    """
    return _axis_rotation("rz", angle, 2)


def from_axis_angle(
    axis: Real[ArrayLike, "*#batch 3"], angle: Real[ArrayLike, "*#batch"]
) -> Float[Array, "*#batch 3 3"]:
    r"""Rotation by ``angle`` about ``axis``: exp(angle * axis / |axis|).

    The axis is normalised here; a zero axis gives the identity.

    Args:
        axis: rotation axes, shape (..., 3).
        angle: angles in radians, shape (...); broadcasts with the axes' batch.

    Returns:
        Rotation matrices, shape (broadcast(...), 3, 3).

    Examples:
        >>> R = so3.from_axis_angle(jnp.array([0.0, 0.0, 2.0]), jnp.pi / 2)
        >>> print(so3.apply(R, jnp.array([1.0, 0.0, 0.0])).round(4))
        [0. 1. 0.]
    """
    (axis, angle), dtype = prepare("from_axis_angle", ("axis", axis, (3,)), ("angle", angle, ()))
    norm = safe_norm(axis, keepdims=True)
    unit = safe_divide(axis, norm, axis)
    unit, angle = broadcast_batch((unit, 1), (angle, 0))
    return exp_raw(angle[..., None] * unit).astype(dtype)


def to_axis_angle(
    R: Real[ArrayLike, "*batch 3 3"],
) -> tuple[Float[Array, "*batch 3"], Float[Array, "*batch"]]:
    r"""Unit axis and angle in [0, pi] of a rotation, from the quaternion (w, v) of R.

    angle = 2 atan2(|v|, w) (w >= 0), axis = v / |v|. At the identity the axis is
    undefined and (1, 0, 0) is returned; at angle pi the axis is defined up to sign.

    Args:
        R: rotation matrices, shape (..., 3, 3).

    Returns:
        (axis, angle): shapes (..., 3) and (...).

    Examples:
        >>> axis, angle = so3.to_axis_angle(so3.ry(0.7))
        >>> print(axis.round(4), angle.round(4))
        [0. 1. 0.] 0.7
    """
    (R,), dtype = prepare("to_axis_angle", ("R", R, (3, 3)))
    q = from_matrix_fused_raw(R)
    v = q[..., 1:]
    norm = safe_norm(v, keepdims=True)
    x_axis = jnp.zeros_like(v).at[..., 0].set(1.0)
    axis = safe_divide(v, norm, x_axis)
    angle = 2.0 * atan2(norm[..., 0], q[..., 0])
    return axis.astype(dtype), angle.astype(dtype)


def project(M: Real[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch 3 3"]:
    r"""Nearest rotation in the Frobenius norm (the 9D representation's mapping).

    The orthogonal Procrustes solution with the determinant fixed, R = U diag(1, 1,
    det(U V^T)) V^T for M = U S V^T, computed without an SVD: Horn's quaternion method,
    the top eigenvector of a symmetric 4x4 matrix in closed form (Newton on its
    characteristic quartic, then an adjugate column), all plain arithmetic that
    vectorises. Reflections (det M < 0) get the best rotation; rank 2 is unique and exact;
    rank 1 (M = s u v^T) returns one of the optimal rotations (R v = u); M = 0 returns the
    identity. A custom derivative (that of the polar factor) keeps the gradient finite at
    rotations, where the singular values repeat; it is singular only where the problem is
    (s_2 + det s_3 = 0).

    Args:
        M: matrices, shape (..., 3, 3).

    Returns:
        Rotation matrices, shape (..., 3, 3).

    References:
        Horn 1987, "Closed-form solution of absolute orientation using unit quaternions",
        JOSA A 4(4); Levinson et al. 2020, "An analysis of SVD for deep rotation
        estimation", NeurIPS; Higham 1986 (polar decomposition).

    Examples:
        >>> print(so3.log(so3.project(2.0 * so3.rz(0.3))).round(4))
        [0.  0.  0.3]
        >>> print(so3.is_rotation(so3.project(so3.rz(0.3) + 0.01)))
        True
    """
    (M,), dtype = prepare("project", ("M", M, (3, 3)))
    return _project_raw(M).astype(dtype)


def is_rotation(
    R: Real[ArrayLike, "*batch 3 3"], atol: float | None = None
) -> Bool[Array, "*batch"]:
    r"""Whether R is a rotation: max |R^T R - I| <= atol and |det R - 1| <= atol.

    Traceable (returns a boolean array; works under jit). NaN gives False.

    Args:
        R: matrices, shape (..., 3, 3).
        atol: tolerance; default sqrt(eps) of the dtype (3.5e-4 float32, 1.5e-8 float64).

    Returns:
        Booleans, shape (...).

    Examples:
        >>> print(so3.is_rotation(so3.rx(0.3)), so3.is_rotation(2.0 * so3.rx(0.3)))
        True False
    """
    R = jnp.asarray(R)
    check_shape("is_rotation", "R", R, (3, 3))
    dtype = float_dtype(R)
    R = R.astype(compute_dtype(dtype))
    tol = default_atol(dtype) if atol is None else atol
    gram = jnp.einsum("...ji,...jk->...ik", R, R)
    err = gram - jnp.broadcast_to(jnp.eye(3, dtype=R.dtype), gram.shape)
    orth = jnp.max(jnp.abs(err), axis=(-2, -1)) <= tol
    det = jnp.linalg.det(R)
    return orth & (jnp.abs(det - 1.0) <= tol)


def random(
    key: Array, shape: Sequence[int] = (), dtype: DTypeLike | None = None
) -> Float[Array, "*batch 3 3"]:
    r"""Haar-uniform random rotations, reproducible from ``key``.

    Shoemake's uniform unit quaternions mapped to matrices.

    Args:
        key: a ``jax.random`` key.
        shape: batch shape.
        dtype: floating dtype (default: JAX's default float).

    Returns:
        Rotation matrices, shape (*shape, 3, 3).

    References:
        Shoemake 1992, "Uniform random rotations", Graphics Gems III.

    Examples:
        >>> R = so3.random(jax.random.key(0), (4,))
        >>> print(R.shape, bool(so3.is_rotation(R).all()))
        (4, 3, 3) True
    """
    dtype = jnp.dtype(dtype) if dtype is not None else default_float()
    q = random_raw(key, tuple(shape), dtype)
    return to_matrix_raw(q).astype(dtype)
