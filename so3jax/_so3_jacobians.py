r"""The Jacobians of SO(3): right and left, their inverses, and that of a rotated vector.

Solà et al., "A micro Lie theory for state estimation in robotics", arXiv:1812.01537
(2018), Sec. 4 and App. B.
"""

from __future__ import annotations

from jax import Array
from jax.typing import ArrayLike

from ._numerics import (
    prepare,
)
from ._skew import hat_raw
from ._so3 import (
    matvec_raw,
    right_jacobian_inverse_raw,
    right_jacobian_raw,
)
from ._typing import Float, Real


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
