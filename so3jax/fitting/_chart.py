r"""The tangent chart of the Lie least-squares solvers: retraction and normal equations.

The unknown y is a pytree of rotation matrices and ordinary arrays; its tangent is one
flat vector delta, and ``retract`` moves R <- exp(w) R (w in the world frame) and
x <- x + dx. ``normal_equations`` forms the IRLS-weighted J^T W J, J^T W r and the half
cost of a residual pytree linearised in that chart.
"""

from typing import Any

import jax
import jax.numpy as jnp
from jax import Array
from jaxtyping import PyTree

import so3jax as so3

from .._solvers.robust import RobustLoss


def _rotation_flags(y: PyTree[Array], rotations: Any) -> list[bool]:
    leaves = jax.tree_util.tree_leaves(y)
    if rotations is None:
        return [x.ndim >= 2 and x.shape[-2:] == (3, 3) for x in leaves]
    flags = jax.tree_util.tree_leaves(rotations)
    if len(flags) != len(leaves):
        raise ValueError(
            f"rotations: expected one flag per leaf of y ({len(leaves)}), got {len(flags)}"
        )
    return [bool(f) for f in flags]


def tangent_size(y: PyTree[Array], rotations: Any = None) -> int:
    """Dimension k of the tangent space at y: 3 per rotation, one per other entry.

    Examples:
        >>> print(fitting.tangent_size((so3.identity(), jnp.zeros(3))))
        6
    """
    leaves = jax.tree_util.tree_leaves(y)
    flags = _rotation_flags(y, rotations)
    return sum(x.size // 3 if rot else x.size for x, rot in zip(leaves, flags, strict=True))


def retract(y: PyTree[Array], delta: Array, rotations: Any = None) -> PyTree[Array]:
    r"""Move y along a flat tangent vector: R <- exp(w) R, x <- x + dx, leaf by leaf.

    Args:
        y: a pytree of rotation matrices (..., 3, 3) and other arrays.
        delta: shape (k,), k = ``tangent_size(y)``; for each leaf in pytree order, its
            rotation vectors (world frame, radians) or its increments, flattened.
        rotations: which leaves are rotations: a pytree of bools with y's structure,
            or None for every leaf whose last two axes are (3, 3).

    Returns:
        The moved pytree, same structure, shapes and dtypes as y.

    Examples:
        >>> R, t = fitting.retract((so3.identity(), jnp.zeros(3)), jnp.array([0, 0, 0.5, 1, 2, 3]))
        >>> print(so3.log(R), t)
        [0.  0.  0.5] [1. 2. 3.]
    """
    leaves, treedef = jax.tree_util.tree_flatten(y)
    moved, start = [], 0
    for x, rot in zip(leaves, _rotation_flags(y, rotations), strict=True):
        size = x.size // 3 if rot else x.size
        part = delta[start : start + size]
        if rot:
            moved.append(so3.lplus(x, part.reshape(x.shape[:-1])))
        else:
            moved.append(x + part.reshape(x.shape))
        start += size
    return jax.tree_util.tree_unflatten(treedef, moved)


def tangent_scale(y: PyTree[Array], rotations: Any) -> Array:
    """Per-coordinate scale of the relative tolerance: 1 for angles, abs(x) otherwise."""
    parts = []
    for x, rot in zip(jax.tree_util.tree_leaves(y), _rotation_flags(y, rotations), strict=True):
        parts.append(jnp.ones(x.size // 3, x.dtype) if rot else jnp.abs(x).ravel())
    return jnp.concatenate(parts)


def normal_equations(
    residual: PyTree[Array], jac: PyTree[Array], loss: RobustLoss
) -> tuple[Array, Array, Array]:
    """The IRLS normal equations of residual blocks and their Jacobians.

    Args:
        residual: a pytree of residual arrays (blocks as in the module docstring).
        jac: their Jacobians, leaf by leaf the residual's shape plus a trailing tangent
            axis of size k.
        loss: the robust loss of the blocks.

    Returns:
        (0.5 sum_k rho(s_k), g = J^T W r, H = J^T W J), W = rho'(s_k) per block;
        shapes (), (k,), (k, k).

    Examples:
        >>> r, J = jnp.array([[1.0, 0.0]]), jnp.array([[[1.0], [2.0]]])
        >>> half_cost, g, H = fitting.normal_equations(r, J, fitting.RobustLoss())
        >>> print(half_cost, g, H)
        0.5 [1.] [[5.]]
    """
    half_cost, grad, hess = 0.0, 0.0, 0.0
    for r, J in zip(
        jax.tree_util.tree_leaves(residual), jax.tree_util.tree_leaves(jac), strict=True
    ):
        block = r.shape[-1] if r.ndim >= 2 else 1
        r = r.reshape(-1, block)
        s = jnp.sum(r * r, axis=-1)
        # Two-dimensional products: XLA's CPU dot is much faster on (m, k) than on the
        # (blocks, d, k) form.
        J = J.reshape(r.size, J.shape[-1])
        if loss.kind is None:
            half_cost = half_cost + 0.5 * jnp.sum(s)
            WJ = J
        else:
            half_cost = half_cost + 0.5 * jnp.sum(loss.rho(s))
            WJ = J * jnp.repeat(loss.weight(s), block)[:, None]
        grad = grad + WJ.T @ r.reshape(-1)
        hess = hess + WJ.T @ J
    return jnp.asarray(half_cost), jnp.asarray(grad), jnp.asarray(hess)
