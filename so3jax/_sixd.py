r"""The continuous 6D representation of rotations (Zhou et al., CVPR 2019).

A rotation is stored as its first two columns, x = (r_1, r_2), shape (..., 6); the
map back is Gram-Schmidt. The 9D representation's map is ``project`` (SVD).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from ._numerics import eps, prepare, safe_divide
from ._typing import Float, Real

# a2 counts as parallel to a1 when its component orthogonal to b1 is below this many
# ulp of |a2|: there its direction is rounding noise.
_PARALLEL_ULPS = 16.0


def _dot(u: Array, v: Array) -> Array:
    return jnp.sum(u * v, axis=-1, keepdims=True)


def _reject(v: Array, unit: Array) -> Array:
    """v minus its component along ``unit``."""
    return v - _dot(v, unit) * unit


def _normalize(v: Array, v_sq: Array, degenerate: Array) -> Array:
    """v / |v| where not ``degenerate`` (double where: the unused branch stays finite)."""
    return v / jnp.sqrt(jnp.where(degenerate, 1.0, v_sq))


def _rescale(v: Array) -> Array:
    """v / max |v_i| (v itself when 0): only directions matter, and squares of the
    rescaled vector neither overflow nor underflow. NaN propagates through the max."""
    scale = jnp.max(jnp.abs(v), axis=-1, keepdims=True)
    return safe_divide(v, scale, v)


def from_6d_raw(x: Array) -> Array:
    a1, a2 = _rescale(x[..., :3]), _rescale(x[..., 3:])
    e_x = jnp.zeros_like(a1).at[..., 0].set(1.0)

    a1_sq = _dot(a1, a1)
    zero1 = a1_sq == 0.0  # NaN compares False and propagates
    b1 = jnp.where(zero1, e_x, _normalize(a1, a1_sq, zero1))

    # Gram-Schmidt twice ("twice is enough"): one pass leaves b2 . b1 of order
    # eps |a2| / |u| when a2 is nearly parallel to a1.
    u = _reject(_reject(a2, b1), b1)
    u_sq = _dot(u, u)
    parallel = u_sq <= (_PARALLEL_ULPS * eps(x)) ** 2 * _dot(a2, a2)

    # Fallback direction: the coordinate axis least aligned with b1, made orthogonal.
    k = jnp.argmin(jnp.abs(b1), axis=-1)
    e_k = jax.nn.one_hot(k, 3, dtype=x.dtype)
    f = _reject(_reject(e_k, b1), b1)
    f = f / jnp.sqrt(_dot(f, f))  # |f|^2 >= 2/3
    b2 = jnp.where(parallel, f, _normalize(u, u_sq, parallel))
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], axis=-1)


def from_6d(x: Real[ArrayLike, "*batch 6"]) -> Float[Array, "*batch 3 3"]:
    r"""Rotation matrix from the 6D representation: Gram-Schmidt on two 3-vectors.

    With x = (a1, a2): b1 = a1 / |a1|, b2 = u / |u| with u = a2 - (b1 . a2) b1,
    b3 = b1 x b2, and R = [b1 b2 b3] (columns). Continuous (and smooth) wherever a1
    and a2 are linearly independent; ``to_6d(from_6d(x))`` is x with a1 normalised
    and a2 orthonormalised against it.

    Any scale works (each vector is first divided by its largest entry, so squares
    neither overflow nor underflow). Degenerate input never raises and still gives a
    rotation: a1 = 0 is taken as e_x; a2 parallel to a1 (|u| <= 16 eps |a2|, a2 = 0
    included) gives b2 = the coordinate axis least aligned with b1 (the first such
    axis on ties), made orthogonal to b1 and normalised. Gradients stay finite there
    (zero along the fallback). NaN in gives NaN out.

    Args:
        x: 6D representations (first column, then second column), shape (..., 6).

    Returns:
        Rotation matrices, shape (..., 3, 3).

    References:
        Zhou, Barnes, Lu, Yang, Li, "On the Continuity of Rotation Representations in
        Neural Networks", CVPR 2019 (Section 4.2, the Gram-Schmidt map).

    Examples:
        >>> R = so3.from_6d(jnp.array([2.0, 0.0, 0.0, 1.0, 1.0, 0.0]))  # any scale
        >>> print(R.round(4))
        [[1. 0. 0.]
         [0. 1. 0.]
         [0. 0. 1.]]
    """
    (x,), dtype = prepare("from_6d", ("x", x, (6,)))
    return from_6d_raw(x).astype(dtype)


def to_6d(R: Real[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch 6"]:
    r"""The 6D representation of a rotation: its first two columns, (R e_1, R e_2).

    Args:
        R: rotation matrices, shape (..., 3, 3).

    Returns:
        x = (R[..., :, 0], R[..., :, 1]) concatenated, shape (..., 6).

    References:
        Zhou et al., "On the Continuity of Rotation Representations in Neural
        Networks", CVPR 2019.

    Examples:
        >>> print(so3.to_6d(so3.rz(jnp.pi / 2)).round(4))
        [ 0.  1.  0. -1.  0.  0.]
        >>> R = so3.rx(0.4)
        >>> print(bool(jnp.allclose(so3.from_6d(so3.to_6d(R)), R, atol=1e-6)))
        True
    """
    (R,), dtype = prepare("to_6d", ("R", R, (3, 3)))
    return jnp.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1).astype(dtype)
