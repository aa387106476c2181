r"""The manifold search of ``solve_pnp``: minimise r^T Omega r over SO(3), r = vec(R).

Damped Gauss-Newton steps on exp(d) R from many starts at once (the tangent-space
Hessian 2 J^T Omega J is that of SQPnP's SQP step), optionally with the exact Riemannian
Hessian where it is positive definite, and a last undamped Newton step. All 3x3 algebra
is written out: these run vmapped over thousands of problems and starts, where a
batched LAPACK call per step would cost more than the arithmetic.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

import so3jax as so3


def mv(omega: Array, r: Array) -> Array:
    """Omega r for the rows of r (k, 9) (Omega is symmetric)."""
    return r @ omega


def _tangents(R: Array) -> Array:
    """J (..., 3, 9): row k is vec(hat(e_k) R), the derivative of exp(d) R along d_k."""
    r0, r1, r2 = R[..., 0, :], R[..., 1, :], R[..., 2, :]
    z = jnp.zeros_like(r0)
    rows = [(z, -r2, r1), (r2, z, -r0), (-r1, r0, z)]
    return jnp.stack([jnp.concatenate(row, axis=-1) for row in rows], axis=-2)


def solve3(A: Array, b: Array) -> Array:
    """A^{-1} b for a symmetric positive definite 3x3 A by the adjugate; 0 if det <= 0."""
    a00, a01, a02 = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    a11, a12, a22 = A[..., 1, 1], A[..., 1, 2], A[..., 2, 2]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    x = jnp.stack(
        [c00 * b0 + c01 * b1 + c02 * b2, c01 * b0 + c11 * b1 + c12 * b2,
         c02 * b0 + c12 * b1 + c22 * b2], axis=-1,
    )  # fmt: skip
    ok = det > 0
    return jnp.where(ok[..., None], x / jnp.where(ok, det, 1)[..., None], 0)


def _positive_definite(A: Array) -> Array:
    """Sylvester's criterion on a symmetric 3x3 A, with a margin relative to its trace."""
    margin = 64 * jnp.finfo(A.dtype).eps * jnp.trace(A, axis1=-2, axis2=-1)
    a00, a01, a02 = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    a11, a12, a22 = A[..., 1, 1], A[..., 1, 2], A[..., 2, 2]
    m2 = a00 * a11 - a01 * a01
    det = (
        a00 * (a11 * a22 - a12 * a12)
        - a01 * (a01 * a22 - a12 * a02)
        + a02 * (a01 * a12 - a11 * a02)
    )
    return (a00 > margin) & (m2 > margin * a00) & (det > margin * m2)


def _hessians(R: Array, y: Array, omega: Array) -> tuple[Array, Array, Array]:
    """(gradient, Gauss-Newton Hessian, exact Hessian) of r^T Omega r at the rotations
    R (k, 3, 3), y = Omega r (k, 9), in the coordinates d of exp(d) R. The exact Hessian
    adds the second-order term of exp: tr((E_k E_l + E_l E_k) R Y^T) = C_kl + C_lk -
    2 tr(C) delta_kl, C = R Y^T, Y = mat(y)."""
    k = R.shape[0]
    J = _tangents(R)
    grad = 2 * jnp.sum(J * y[:, None, :], axis=-1)
    # One (3 k, 9) x (9, 9) product per problem: a dot is faster here than a fused sum.
    omega_J = (J.reshape(3 * k, 9) @ omega).reshape(k, 3, 9)
    gn = 2 * jnp.sum(J[:, :, None, :] * omega_J[:, None, :, :], axis=-1)
    C = R @ jnp.swapaxes(y.reshape(k, 3, 3), -1, -2)
    eye = jnp.eye(3, dtype=R.dtype)
    trace = jnp.trace(C, axis1=-2, axis2=-1)[:, None, None]
    exact = gn + C + jnp.swapaxes(C, -1, -2) - 2 * trace * eye[None]
    return grad, gn, exact


def flat(R: Array) -> Array:
    return R.reshape(R.shape[:-2] + (9,))


def search(R: Array, omega: Array, steps: int, newton: bool) -> tuple[Array, Array]:
    """Damped Gauss-Newton from every start at once (R: (k, 3, 3)); (R, cost) after it.
    With ``newton`` the exact Hessian replaces Gauss-Newton's where it is positive
    definite: quadratic convergence near a minimum, where Gauss-Newton's is linear
    (the residual r^T Omega r is not zero with noise)."""
    dtype = R.dtype
    eye = jnp.eye(3, dtype=dtype)
    floor = 16 * jnp.finfo(dtype).eps  # Omega has trace 1: an absolute damping floor

    def step(_, state):
        R, y, cost, lam = state
        grad, gn, exact = _hessians(R, y, omega)
        scale = jnp.trace(gn, axis1=-2, axis2=-1) / 3 + floor
        if newton:
            gn = jnp.where(_positive_definite(exact)[:, None, None], exact, gn)
        H = gn + (lam * scale + floor)[:, None, None] * eye[None]
        R_new = so3.exp(-solve3(H, grad)) @ R
        y_new = mv(omega, flat(R_new))
        cost_new = jnp.sum(flat(R_new) * y_new, axis=-1)
        better = cost_new <= cost
        R = jnp.where(better[..., None, None], R_new, R)
        y = jnp.where(better[..., None], y_new, y)
        cost = jnp.where(better, cost_new, cost)
        lam = jnp.clip(jnp.where(better, lam / 8, lam * 8), 1e-9, 1e9).astype(dtype)
        return R, y, cost, lam

    y = mv(omega, flat(R))
    cost = jnp.sum(flat(R) * y, axis=-1)
    lam = jnp.full(R.shape[:-2], 1e-6, dtype)
    R, _, cost, _ = jax.lax.fori_loop(0, steps, step, (R, y, cost, lam))
    return R, cost


def newton(R: Array, omega: Array) -> Array:
    """One Newton step with the exact Hessian where it is positive definite, else a
    damped Gauss-Newton one (degenerate data)."""
    grad, gn, exact = (x[0] for x in _hessians(R[None], mv(omega, flat(R)[None]), omega))
    floor = 16 * jnp.finfo(R.dtype).eps
    damped = gn + (jnp.trace(gn) * 1e-6 + floor) * jnp.eye(3, dtype=R.dtype)
    H = jnp.where(_positive_definite(exact), exact, damped)
    return so3.exp(-solve3(H, grad)) @ R
