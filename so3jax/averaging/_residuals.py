r"""Edge residuals of rotation averaging and the costs built on them.

For edge k = (i, j) with measurement R_k ≈ R_i^T R_j, the world-frame residual is

    r_k = log(R_i R_k R_j^T),   theta_k = |r_k| = distance(R_i R_k, R_j).

Under left perturbations R_i <- exp(a) R_i, R_j <- exp(b) R_j, the residual becomes
log(exp(a) E_k exp(-b)) with E_k = R_i R_k R_j^T, so (Solà et al. 2018, Eqs. 143-146)

    d r_k / d a = J_l^{-1}(r_k),   d r_k / d b = -J_r^{-1}(r_k).

Both Jacobians have r_k as an eigenvector of eigenvalue 1 (J^{-1}(r) r = r, and
J_l^{-1}(r)^T = J_r^{-1}(r)), so the gradient of sum_k w_k |r_k|^2 / 2 is exactly
+-w_k r_k at the two ends of each edge, and the Gauss-Newton matrix with the Jacobians
replaced by +-I, the weighted graph Laplacian L_w (x) I_3, differs from the exact one
by O(|r_k|^2) per edge (Chatterjee and Govindu 2013).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

import so3jax as so3


def _t(R: Array) -> Array:
    return jnp.swapaxes(R, -1, -2)


def edge_residuals(R: Array, edges: Array, R_rel: Array) -> Array:
    r"""World-frame residuals r_k = log(R_i R_k R_j^T) of every edge, shape (m, 3).

    Args:
        R: absolute rotations (body to world), shape (n, 3, 3).
        edges: (m, 2) integer node indices (i, j).
        R_rel: measurements R_k ≈ R_i^T R_j, shape (m, 3, 3).

    Returns:
        (m, 3) rotation vectors; their norms are the edges' geodesic errors, and their
        Jacobians under R <- exp(a) R are J_l^{-1}(r_k) at i and -J_r^{-1}(r_k) at j.

    Examples:
        >>> R = jnp.stack([so3.identity(), so3.rz(0.3)])
        >>> print(averaging.edge_residuals(R, jnp.array([[0, 1]]), so3.rz(0.2)[None]).round(4))
        [[ 0.  0. -0.1]]
    """
    i, j = edges[:, 0], edges[:, 1]
    return so3.log(R[i] @ R_rel @ _t(R[j]))


def edge_angles(R: Array, edges: Array, R_rel: Array) -> Array:
    """Geodesic error of every edge, distance(R_i R_k, R_j) in [0, pi], shape (m,).

    Examples:
        >>> R = jnp.stack([so3.identity(), so3.rz(0.3)])
        >>> print(averaging.edge_angles(R, jnp.array([[0, 1]]), so3.rz(0.2)[None]).round(4))
        [0.1]
    """
    i, j = edges[:, 0], edges[:, 1]
    return so3.distance(R[i] @ R_rel, R[j])


def chordal_cost(R: Array, edges: Array, R_rel: Array, weights: Array) -> Array:
    """sum_k w_k ||R_i R_k - R_j||_F^2 = sum_k w_k 8 sin^2(theta_k / 2) (gtsam's Shonan cost
    up to its factor 1/2), from the angles, accurate for small errors.

    Examples:
        >>> R = jnp.stack([so3.identity(), so3.rz(0.3)])
        >>> cost = averaging.chordal_cost(R, jnp.array([[0, 1]]), so3.rz(0.2)[None], jnp.ones(1))
        >>> print(cost.round(6))
        0.019983
    """
    return chordal_cost_of_angles(edge_angles(R, edges, R_rel), weights)


def chordal_cost_of_angles(theta: Array, weights: Array) -> Array:
    """sum_k w_k 8 sin^2(theta_k / 2): ``chordal_cost`` from the edges' residual angles."""
    s = jnp.sin(theta / 2)
    return jnp.sum(weights * 8 * s * s)
