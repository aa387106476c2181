"""hat and vee: R^3 <-> so(3), the skew-symmetric (cross-product) matrices."""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from ._numerics import prepare
from ._typing import Float, Real


def hat_raw(w: Array) -> Array:
    """hat without checks, for internal use on prepared arrays."""
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([zero, -z, y], axis=-1),
            jnp.stack([z, zero, -x], axis=-1),
            jnp.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def cross(a: Array, b: Array) -> Array:
    """a x b on the last axis, written out (jnp.cross is slower under jit on CPU)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def det3(M: Array) -> Array:
    """Determinants of 3x3 matrices (..., 3, 3): row 0 . (row 1 x row 2)."""
    return jnp.sum(M[..., 0, :] * cross(M[..., 1, :], M[..., 2, :]), axis=-1)


def hat(w: Real[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    r"""The cross-product matrix [w]x, so that hat(w) @ v = w x v.

    [w]x = [[0, -w_z, w_y], [w_z, 0, -w_x], [-w_y, w_x, 0]].

    Args:
        w: vectors, shape (..., 3).

    Returns:
        Skew-symmetric matrices, shape (..., 3, 3).

    References:
        Solà et al. 2018, arXiv:1812.01537, Eq. (9).

    Examples:
        >>> print(so3.hat(jnp.array([1.0, 2.0, 3.0])))
        [[ 0. -3.  2.]
         [ 3.  0. -1.]
         [-2.  1.  0.]]
    """
    (w,), dtype = prepare("hat", ("w", w, (3,)))
    return hat_raw(w).astype(dtype)


def vee(W: Real[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch 3"]:
    r"""The inverse of ``hat``: the vector w with hat(w) = W for skew-symmetric W.

    For a general square matrix it returns the vector of its skew-symmetric part,
    w = ((W_32 - W_23) / 2, (W_13 - W_31) / 2, (W_21 - W_12) / 2), i.e.
    vee((W - W^T) / 2): the orthogonal projection onto so(3).

    Args:
        W: matrices, shape (..., 3, 3).

    Returns:
        Vectors, shape (..., 3).

    Examples:
        >>> print(so3.vee(so3.hat(jnp.array([1.0, 2.0, 3.0]))))
        [1. 2. 3.]
    """
    (W,), dtype = prepare("vee", ("W", W, (3, 3)))
    w = 0.5 * jnp.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]],
        axis=-1,
    )
    return w.astype(dtype)
