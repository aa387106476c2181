r"""Residuals of pose fitting and camera models, with closed-form Jacobians.

The unknown is a pose y = (R, t), R (3, 3), t (3,), acting as R p + t. The Jacobians are
in the tangent coordinates of ``LieLevenbergMarquardt`` (R <- exp(w) R, t <- t + dt),
where the derivative of a rotated point is the seed lecture's linearised rotation,
d/dw [exp(w) R p] = -[R p]x = ``so3jax.apply_jacobian(R, p)``: the 3D-3D Jacobian of
point i is [apply_jacobian(R, p_i), I], the reprojection one d pi / dP times that.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

import so3jax as so3

from .._solvers.robust import RobustLoss
from ._chart import normal_equations

# ---------------------------------------------------------------------------
# Camera models: P_cam (..., 3) -> image points (..., 2)
# ---------------------------------------------------------------------------


def pinhole(P: Array, intrinsics: Array | None = None) -> Array:
    r"""Pinhole camera looking down +z: u = fx x / z + cx, v = fy y / z + cy.

    Args:
        P: points in the camera frame, shape (..., 3).
        intrinsics: (fx, fy, cx, cy), shape (4,); None means (1, 1, 0, 0)
            (normalised image coordinates).

    Returns:
        Image points, shape (..., 2). Points with z <= 0 give finite or infinite
        values (no guard): ``fit_camera_pose`` flags them with ``pinhole_in_front``.

    Examples:
        >>> print(fitting.pinhole(jnp.array([1.0, 2.0, 4.0]), jnp.array([500.0, 500, 320, 240])))
        [445. 490.]
    """
    xy = P[..., :2] / P[..., 2:3]
    if intrinsics is None:
        return xy
    intrinsics = jnp.asarray(intrinsics, P.dtype)
    return xy * jnp.broadcast_to(intrinsics[:2], xy.shape) + jnp.broadcast_to(
        intrinsics[2:], xy.shape
    )


def normalised_coordinates(uv: Array, intrinsics: Array | None) -> Array:
    """The inverse of ``pinhole``'s intrinsics: ((u - cx) / fx, (v - cy) / fy), shape
    (..., 2); None: uv unchanged."""
    if intrinsics is None:
        return uv
    intrinsics = jnp.asarray(intrinsics, uv.dtype)
    offset = jnp.broadcast_to(intrinsics[2:], uv.shape)
    return (uv - offset) / jnp.broadcast_to(intrinsics[:2], uv.shape)


def pinhole_in_front(P: Array) -> Array:
    """Cheirality of ``pinhole``: z > 0. Shape (..., 3) -> (...).

    Examples:
        >>> print(fitting.pinhole_in_front(jnp.array([[0.0, 0, 1], [0, 0, -1]])))
        [ True False]
    """
    return P[..., 2] > 0


def bal_project(P: Array, camera: Array) -> Array:
    r"""BAL's camera model (Bundler convention: the camera looks down -z).

    p = -P_xy / P_z, pixel = f (1 + k1 |p|^2 + k2 |p|^4) p.

    Args:
        P: points in the camera frame, shape (..., 3).
        camera: (f, k1, k2), shape (3,).

    Returns:
        Pixel coordinates relative to the image centre, shape (..., 2).

    Examples:
        >>> print(fitting.bal_project(jnp.array([1.0, 2.0, -4.0]), jnp.array([500.0, 0, 0])))
        [125. 250.]

    References:
        Agarwal, Snavely, Seitz, Szeliski, "Bundle adjustment in the large", ECCV 2010.
    """
    camera = jnp.asarray(camera, P.dtype)
    p = -P[..., :2] / P[..., 2:3]
    r2 = jnp.sum(p * p, axis=-1, keepdims=True)
    f, k1, k2 = camera[0], camera[1], camera[2]
    return f * (1 + k1 * r2 + k2 * r2 * r2) * p


def bal_in_front(P: Array) -> Array:
    """Cheirality of ``bal_project``: z < 0. Shape (..., 3) -> (...).

    Examples:
        >>> print(fitting.bal_in_front(jnp.array([[0.0, 0, 1], [0, 0, -1]])))
        [False  True]
    """
    return P[..., 2] < 0


def _pinhole_derivative(P: Array, intrinsics: Array | None) -> Array:
    """d pinhole / dP, shape (..., 2, 3)."""
    x, y, z = P[..., 0], P[..., 1], P[..., 2]
    inv_z = 1 / z
    fx, fy = (1.0, 1.0) if intrinsics is None else (intrinsics[0], intrinsics[1])
    zero = jnp.zeros_like(z)
    row_u = jnp.stack([fx * inv_z, zero, -fx * x * inv_z * inv_z], axis=-1)
    row_v = jnp.stack([zero, fy * inv_z, -fy * y * inv_z * inv_z], axis=-1)
    return jnp.stack([row_u, row_v], axis=-2)


def _bal_derivative(P: Array, camera: Array) -> Array:
    """d bal_project / dP, shape (..., 2, 3): d pi / dp (2 x 2) times dp / dP (2 x 3)."""
    f, k1, k2 = camera[0], camera[1], camera[2]
    inv_z = 1 / P[..., 2]
    p = -P[..., :2] * inv_z[..., None]
    r2 = jnp.sum(p * p, axis=-1)
    distortion = 1 + k1 * r2 + k2 * r2 * r2
    slope = 2 * (k1 + 2 * k2 * r2)  # d distortion / dp = slope * p
    eye = jnp.broadcast_to(jnp.eye(2, dtype=P.dtype), p.shape[:-1] + (2, 2))
    outer = p[..., :, None] * p[..., None, :]
    dpi_dp = f * (distortion[..., None, None] * eye + slope[..., None, None] * outer)
    # p = -P_xy / z: dp/dP_xy = -I / z, dp/dz = P_xy / z^2 = -p / z.
    dp_dP = jnp.concatenate(
        [-inv_z[..., None, None] * eye, (-p * inv_z[..., None])[..., :, None]], axis=-1
    )
    return dpi_dp @ dp_dP


# Closed forms of the built-in models' derivatives; other models go through jax.jacfwd.
_DERIVATIVES: dict[Callable, Callable] = {
    pinhole: _pinhole_derivative,
    bal_project: _bal_derivative,
}
_IN_FRONT: dict[Callable, Callable] = {pinhole: pinhole_in_front, bal_project: bal_in_front}


def camera_derivative(project: Callable, P: Array, camera: Any) -> Array:
    """d project(P, camera) / dP, shape (n, 2, 3): closed form for the built-in models,
    ``jax.jacfwd`` point by point otherwise."""
    closed = _DERIVATIVES.get(project)
    if closed is not None:
        return closed(P, camera)
    return jax.vmap(jax.jacfwd(lambda p: project(p, camera)))(P)


def _no_cheirality(P: Array) -> Array:
    return jnp.ones(P.shape[:-1], bool)


def default_in_front(project: Callable) -> Callable[[Array], Array]:
    """The cheirality test of a built-in model; for other models every point passes."""
    return _IN_FRONT.get(project, _no_cheirality)


# ---------------------------------------------------------------------------
# Residuals of one problem (the solvers vmap them over a batch)
# ---------------------------------------------------------------------------


def _sqrt_weights(args: tuple, n: int, dtype) -> Array:
    return jnp.ones(n, dtype) if len(args) < 3 else jnp.sqrt(args[2]).astype(dtype)


def rigid_residuals(y: tuple[Array, Array], args: tuple) -> Array:
    r"""3D-3D residuals r_i = sqrt(w_i) (R p_i + t - q_i) of one problem.

    The residual function of ``fit_rigid``, in the form ``optimistix.least_squares``
    takes: ``optx.least_squares(rigid_residuals, LieLevenbergMarquardt(...), (R0, t0),
    (P, Q))``.

    Args:
        y: the pose (R, t), shapes (3, 3), (3,).
        args: (P, Q) or (P, Q, weights): points (n, 3) each, weights (n,) >= 0.

    Returns:
        Residual vectors, shape (n, 3).

    Examples:
        >>> P = jnp.eye(3)
        >>> print(fitting.rigid_residuals((so3.identity(), jnp.zeros(3)), (P, P)))
        [[0. 0. 0.]
         [0. 0. 0.]
         [0. 0. 0.]]
    """
    (R, t), (P, Q) = y, args[:2]
    sqrt_w = _sqrt_weights(args, P.shape[0], P.dtype)
    return (P @ R.T + t[None, :] - Q) * sqrt_w[:, None]


def rigid_jacobian(y: tuple[Array, Array], args: tuple) -> tuple[Array, Array]:
    """``rigid_residuals`` and their Jacobian (n, 3, 6): sqrt(w_i) [apply_jacobian(R, p_i), I].

    Examples:
        >>> r, J = fitting.rigid_jacobian((so3.identity(), jnp.zeros(3)), (jnp.eye(3), jnp.eye(3)))
        >>> print(J.shape)
        (3, 3, 6)
    """
    (R, t), (P, Q) = y, args[:2]
    sqrt_w = _sqrt_weights(args, P.shape[0], P.dtype)
    RP = P @ R.T
    residual = (RP + t[None, :] - Q) * sqrt_w[:, None]
    rotation = so3.apply_jacobian(R, P)
    translation = jnp.broadcast_to(jnp.eye(3, dtype=P.dtype), rotation.shape)
    jac = jnp.concatenate([rotation, translation], axis=-1) * sqrt_w[:, None, None]
    return residual, jac


def rigid_normal_equations(
    y: tuple[Array, Array], args: tuple, loss: RobustLoss
) -> tuple[Array, Array, Array]:
    r"""The IRLS normal equations of ``rigid_residuals`` from weighted moments.

    The same (0.5 cost, J^T W r, J^T W J) as ``normal_equations(*rigid_jacobian(y,
    args), loss)`` without forming the (n, 3, 6) Jacobian: with m_i = w_i rho'(s_i) and
    u_i = R p_i, J^T W J = [[sum m_i (|u_i|^2 I - u_i u_i^T), hat(sum m_i u_i)],
    [., sum m_i I]] and J^T W r = [sum m_i u_i x r_i, sum m_i r_i].

    Examples:
        >>> P = jnp.eye(3)
        >>> half_cost, g, H = fitting.rigid_normal_equations(
        ...     (so3.identity(), jnp.zeros(3)), (P, P), fitting.RobustLoss())
        >>> print(H.shape, float(half_cost))
        (6, 6) 0.0
    """
    (R, t), (P, Q) = y, args[:2]
    w = jnp.ones(P.shape[0], P.dtype) if len(args) < 3 else args[2]
    u = P @ R.T
    r = u + t[None, :] - Q
    s = w * jnp.sum(r * r, axis=-1)
    m = w if loss.kind is None else w * loss.weight(s)
    grad = jnp.concatenate([m @ jnp.cross(u, r), m @ r])
    mu = u * m[:, None]
    eye = jnp.eye(3, dtype=P.dtype)
    H_ww = jnp.sum(mu * u) * eye - mu.T @ u
    H_wt = so3.hat(jnp.sum(mu, axis=0))
    hess = jnp.concatenate(
        [jnp.concatenate([H_ww, H_wt], axis=1), jnp.concatenate([H_wt.T, jnp.sum(m) * eye], axis=1)]
    )
    return 0.5 * jnp.sum(loss.rho(s)), grad, hess


class Reprojection(eqx.Module):
    r"""Reprojection residuals r_i = sqrt(w_i) (project(R X_i + t, camera) - uv_i).

    X_cam = R X + t maps world to camera. A module so that the camera model is part of
    a hashable residual function: ``Reprojection(pinhole)`` is the residual function
    of ``fit_camera_pose`` with a pinhole camera, for ``optimistix.least_squares``.

    Attributes:
        project: camera model ``project(P_cam (..., 3), camera) -> (..., 2)``, applied
            point by point (a module-level function or an ``equinox.Module``, so that
            it is hashable and compiled once).

    Examples:
        >>> res = fitting.Reprojection(fitting.pinhole)
        >>> X = jnp.array([[0.0, 0.0, 5.0]])
        >>> print(res((so3.identity(), jnp.zeros(3)), (X, jnp.zeros((1, 2)), None)))
        [[0. 0.]]
    """

    project: Callable = eqx.field(static=True)

    def __call__(self, y: tuple[Array, Array], args: tuple) -> Array:
        """Residuals (n, 2); args = (X (n, 3), uv (n, 2), camera[, weights (n,)])."""
        (R, t), (X, uv, camera) = y, args[:3]
        sqrt_w = _sqrt_weights(args[:2] + args[3:], X.shape[0], X.dtype)
        return (self.project(X @ R.T + t[None, :], camera) - uv) * sqrt_w[:, None]

    def jacobian(self, y: tuple[Array, Array], args: tuple) -> tuple[Array, Array]:
        """Residuals and Jacobian (n, 2, 6): d project / dP [apply_jacobian(R, X_i), I].

        With u_i = R X_i, apply_jacobian(R, X_i) = -[u_i]x, so a row d of d project / dP
        gives the row [u_i x d, d]: formed elementwise, without 3x3 products."""
        (R, t), (X, uv, camera) = y, args[:3]
        sqrt_w = _sqrt_weights(args[:2] + args[3:], X.shape[0], X.dtype)
        u = X @ R.T
        P = u + t[None, :]
        residual = (self.project(P, camera) - uv) * sqrt_w[:, None]
        D = camera_derivative(self.project, P, camera)  # (n, 2, 3)
        u_rows = jnp.broadcast_to(u[:, None, :], D.shape)
        jac = jnp.concatenate([jnp.cross(u_rows, D), D], axis=-1)
        return residual, jac * sqrt_w[:, None, None]

    def normal_equations(
        self, y: tuple[Array, Array], args: tuple, loss: RobustLoss
    ) -> tuple[Array, Array, Array]:
        """The IRLS normal equations of the closed-form ``jacobian`` (``normal_equations``)."""
        return normal_equations(*self.jacobian(y, args), loss)
