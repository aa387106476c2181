r"""Multiple rotation averaging: chordal initialisation, robust refinement on SO(3)^n.

Given noisy relative rotations R_ij on the edges (i, j) of a graph (with outliers),
recover the absolute rotations R_i of all nodes. Conventions (the g2o / gtsam
between-factor convention): R_i is body-to-world and the measurement is

    R_rel[k] ≈ R_i^T R_j      for edge k = (i, j).

Structure-from-motion data usually gives world-to-camera rotations C_i with
C_ij ≈ C_j C_i^T; pass ``R_rel = C_ij^T`` (transpose each measurement) and transpose
the returned rotations to get C_i back.

Stage 1, chordal initialisation: minimise sum_k w_k ||X_i R_k - X_j||_F^2 over
unconstrained 3x3 matrices X with X_0 = I (a linear least-squares problem whose
normal operator is the connection Laplacian), solved matrix-free with lineax
conjugate gradients preconditioned by the node degrees, then projected to SO(3)
with ``so3jax.project`` (Martinec and Pajdla, CVPR 2007; Carlone et al., ICRA 2015).

Stage 2, refinement on SO(3)^n: Gauss-Newton in optimistix over tangent increments
d_i (R_i <- R_i exp(d_i), right perturbation), re-centred after every solve, with the
geodesic residuals r_k = log(R_k^T R_i^T R_j) (or the chordal ones
2 sqrt(2) vec(q(R_k^T R_i^T R_j)), whose squared norm is ||R_i R_k - R_j||_F^2),
whose Jacobians come from so3jax's right/left Jacobians; the normal equations are
solved by CG on J^T J applied matrix-free, so memory grows linearly in n + m.

Robust mode: iteratively re-weighted least squares (IRLS) on the geodesic angles
with a Cauchy, Geman-McClure or L1/2 kernel, optionally started by an L1 stage
(weights 1/|r|), after Chatterjee and Govindu (ICCV 2013; TPAMI 2017).

Gauge: node 0 is held at the identity, R[0] = I.

Run ``python examples/rotation_averaging.py`` for the demo (sphere2500 from the gtsam
wheel and a synthetic graph with outliers); it writes
``examples/figures/rotation_averaging.png``.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections import deque
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jax import Array
from jax.custom_derivatives import SymbolicZero
from jax.typing import ArrayLike

import so3jax as so3

ROBUST_KERNELS = ("cauchy", "geman_mcclure", "l_half", "l1")

# ---------------------------------------------------------------------------
# Graph operators (gathers along the edges, segment sums back onto the nodes)
# ---------------------------------------------------------------------------


def _node_sum(values: Array, index: Array, num_nodes: int) -> Array:
    return jax.ops.segment_sum(values, index, num_segments=num_nodes)


def _bmm(A: Array, B: Array) -> Array:
    return jnp.einsum("...ij,...jk->...ik", A, B)


def _bmv(A: Array, v: Array) -> Array:
    return jnp.einsum("...ij,...j->...i", A, v)


def _t(R: Array) -> Array:
    return jnp.swapaxes(R, -1, -2)


def _two_norm(tree: Any) -> Array:
    return jnp.sqrt(sum(jnp.sum(x * x) for x in jax.tree_util.tree_leaves(tree)))


# ---------------------------------------------------------------------------
# Stage 1: chordal initialisation
# ---------------------------------------------------------------------------


@partial(jax.jit, static_argnames=("num_nodes", "cg_max_steps"))
def _chordal_init(
    edges: Array,
    R_rel: Array,
    weights: Array,
    num_nodes: int,
    cg_rtol: float,
    cg_atol: float,
    cg_max_steps: int,
) -> tuple[Array, Array, Array]:
    dtype = R_rel.dtype
    i, j = edges[:, 0], edges[:, 1]
    degree = _node_sum(weights, i, num_nodes) + _node_sum(weights, j, num_nodes)
    # Unknowns: every connected node except the anchor 0; the others map to the identity.
    free = (jnp.arange(num_nodes) != 0) & (degree > 0)
    free3 = free.astype(dtype)[:, None, None]

    def normal(X: Array) -> Array:
        # (A^T W A X)_a = sum_{i_k = a} E_k R_k^T - sum_{j_k = a} E_k, E_k = w_k (X_i R_k - X_j)
        E = weights[:, None, None] * (_bmm(X[i], R_rel) - X[j])
        return _node_sum(_bmm(E, _t(R_rel)), i, num_nodes) - _node_sum(E, j, num_nodes)

    def operator_fn(Y: Array) -> Array:
        return normal(Y * free3) * free3 + Y * (1 - free3)

    eye = jnp.eye(3, dtype=dtype)
    anchor = jnp.zeros((num_nodes, 3, 3), dtype).at[0].set(eye)
    rhs = -normal(anchor) * free3
    structure = jax.ShapeDtypeStruct((num_nodes, 3, 3), dtype)
    operator = lx.FunctionLinearOperator(operator_fn, structure, tags=lx.positive_semidefinite_tag)
    # Jacobi preconditioner: the diagonal 3x3 block of node a is degree_a I.
    inv_degree = jnp.where(free, 1 / jnp.where(free, degree, 1), 1).astype(dtype)
    precond = lx.FunctionLinearOperator(
        lambda Y: Y * inv_degree[:, None, None], structure, tags=lx.positive_semidefinite_tag
    )
    # lineax's default test is elementwise relative to |rhs|, which never passes where
    # rhs is exactly 0 (nodes far from the anchor); test ||r||_2 <= rtol ||rhs||_2.
    atol = cg_rtol * _two_norm(rhs) + cg_atol
    sol = lx.linear_solve(
        operator,
        rhs,
        lx.CG(rtol=0.0, atol=atol, norm=_two_norm, max_steps=cg_max_steps),
        options={"preconditioner": precond},
        throw=False,
    )
    X = sol.value * free3 + anchor
    R = so3.project(X)
    # Isolated nodes have no information: leave them at the identity.
    R = jnp.where(free3 + (jnp.arange(num_nodes) == 0)[:, None, None] > 0, R, eye)
    return R, sol.result == lx.RESULTS.successful, sol.stats["num_steps"]


# ---------------------------------------------------------------------------
# Stage 2: residuals with Jacobians from so3jax, Gauss-Newton in optimistix
# ---------------------------------------------------------------------------


def _is_zero(t: Any) -> bool:
    return isinstance(t, SymbolicZero)


def geodesic_residual_plain(w_i: Array, w_j: Array, A: Array, R_k: Array) -> Array:
    """r = log(R_k^T exp(-w_i) A exp(w_j)), A = R0_i^T R0_j, differentiated by JAX."""
    return so3.log(_bmm(_bmm(_t(R_k), so3.exp(-w_i)), _bmm(A, so3.exp(w_j))))


@jax.custom_jvp
def geodesic_residual(w_i: Array, w_j: Array, A: Array, R_k: Array) -> Array:
    r"""Geodesic edge residual around the linearisation point R0.

    With R_i = R0_i exp(w_i), R_j = R0_j exp(w_j) and A = R0_i^T R0_j:
    r = log(R_k^T R_i^T R_j) = log(R_k^T exp(-w_i) A exp(w_j)), and with B = A exp(w_j),

        dr = J_r^{-1}(r) [ J_r(w_j) dw_j - B^T J_l(w_i) dw_i ].

    Args:
        w_i, w_j: tangent increments, shape (m, 3).
        A: R0_i^T R0_j, shape (m, 3, 3).
        R_k: measurements, shape (m, 3, 3).

    Returns:
        r, shape (m, 3).

    References:
        Solà et al. 2018, arXiv:1812.01537, Eqs. (143)-(146) (right/left Jacobians).
    """
    return geodesic_residual_plain(w_i, w_j, A, R_k)


def _measurement_tangent(plain, w_i, w_j, A, R_k, dA, dR):
    """Tangent of a residual in the measurements (unused by the solver): plain autodiff."""
    if _is_zero(dA) and _is_zero(dR):
        return 0.0
    dA = jnp.zeros_like(A) if _is_zero(dA) else dA
    dR = jnp.zeros_like(R_k) if _is_zero(dR) else dR
    return jax.jvp(lambda A_, R_: plain(w_i, w_j, A_, R_), (A, R_k), (dA, dR))[1]


def _geodesic_jvp(primals, tangents):
    w_i, w_j, A, R_k = primals
    dw_i, dw_j, dA, dR = tangents
    B = _bmm(A, so3.exp(w_j))
    r = so3.log(_bmm(_bmm(_t(R_k), so3.exp(-w_i)), B))
    inner = jnp.zeros_like(r)
    if not _is_zero(dw_j):
        inner = inner + _bmv(so3.right_jacobian(w_j), dw_j)
    if not _is_zero(dw_i):
        inner = inner - _bmv(_t(B), _bmv(so3.left_jacobian(w_i), dw_i))
    dr = _bmv(so3.right_jacobian_inverse(r), inner)
    dr = dr + _measurement_tangent(geodesic_residual_plain, w_i, w_j, A, R_k, dA, dR)
    return r, dr


geodesic_residual.defjvp(_geodesic_jvp, symbolic_zeros=True)


_SQRT8 = 2 * math.sqrt(2.0)


def chordal_residual_plain(w_i: Array, w_j: Array, A: Array, R_k: Array) -> Array:
    """r = 2 sqrt(2) vec(q(E)), q(E) the w >= 0 quaternion of E; differentiated by JAX."""
    E = _bmm(_bmm(_t(R_k), so3.exp(-w_i)), _bmm(A, so3.exp(w_j)))
    q = so3.quat.canonicalize(so3.quat.from_matrix(E))
    return _SQRT8 * q[..., 1:]


@jax.custom_jvp
def chordal_residual(w_i: Array, w_j: Array, A: Array, R_k: Array) -> Array:
    r"""Chordal edge residual in tangent form, r = 2 sqrt(2) vec(q(E)).

    E = R_k^T R_i^T R_j as in ``geodesic_residual`` and q(E) = (cos(t/2), sin(t/2) n)
    its quaternion with w >= 0, so |r|^2 = 8 sin^2(t/2) = ||R_i R_k - R_j||_F^2: the
    same cost as the 9-vector chordal residual, with far less curvature, so Gauss-
    Newton converges in a few steps instead of linearly. With u = J_r(w_j) dw_j -
    B^T J_l(w_i) dw_i (E -> E exp(u)) and q ⊗ (0, u) / 2:

        dr = sqrt(2) (q_w I + [q_v]x) u.

    Args:
        w_i, w_j: tangent increments, shape (m, 3).
        A: R0_i^T R0_j, shape (m, 3, 3).
        R_k: measurements, shape (m, 3, 3).

    Returns:
        r, shape (m, 3).
    """
    return chordal_residual_plain(w_i, w_j, A, R_k)


def _chordal_jvp(primals, tangents):
    w_i, w_j, A, R_k = primals
    dw_i, dw_j, dA, dR = tangents
    B = _bmm(A, so3.exp(w_j))
    E = _bmm(_bmm(_t(R_k), so3.exp(-w_i)), B)
    q = so3.quat.canonicalize(so3.quat.from_matrix(E))
    r = _SQRT8 * q[..., 1:]
    u = jnp.zeros_like(r)
    if not _is_zero(dw_j):
        u = u + _bmv(so3.right_jacobian(w_j), dw_j)
    if not _is_zero(dw_i):
        u = u - _bmv(_t(B), _bmv(so3.left_jacobian(w_i), dw_i))
    dr = (_SQRT8 / 2) * (q[..., :1] * u + jnp.cross(q[..., 1:], u))
    dr = dr + _measurement_tangent(chordal_residual_plain, w_i, w_j, A, R_k, dA, dR)
    return r, dr


chordal_residual.defjvp(_chordal_jvp, symbolic_zeros=True)


def edge_residuals(
    R: Array, edges: Array, R_rel: Array, delta: Array | None = None, cost: str = "geodesic"
) -> Array:
    """Residuals of every edge at R (re-centred) plus tangent increments ``delta`` (n, 3).

    Returns shape (m, 3).
    """
    i, j = edges[:, 0], edges[:, 1]
    if delta is None:
        delta = jnp.zeros(R.shape[:-2] + (3,), R.dtype)
    if cost == "geodesic":
        return geodesic_residual(delta[i], delta[j], _bmm(_t(R[i]), R[j]), R_rel)
    if cost == "chordal":
        return chordal_residual(delta[i], delta[j], _bmm(_t(R[i]), R[j]), R_rel)
    raise ValueError(f"unknown cost {cost!r}: expected 'geodesic' or 'chordal'")


def edge_angles(R: Array, edges: Array, R_rel: Array) -> Array:
    """Geodesic angle of every edge residual, |log(R_k^T R_i^T R_j)|, shape (m,)."""
    return so3.distance(_bmm(R[edges[:, 0]], R_rel), R[edges[:, 1]])


def _costs(R: Array, edges: Array, R_rel: Array, weights: Array) -> tuple[Array, Array]:
    angle = edge_angles(R, edges, R_rel)
    D = _bmm(R[edges[:, 0]], R_rel) - R[edges[:, 1]]
    chordal = jnp.sum(weights * jnp.sum(D * D, axis=(-1, -2)))
    geodesic = jnp.sum(weights * angle * angle)
    return geodesic, chordal


@partial(
    jax.jit,
    static_argnames=("cost", "max_steps", "cg_max_steps"),
)
def _refine_solve(
    R0: Array,
    edges: Array,
    R_rel: Array,
    weights: Array,
    free: Array,
    cost: str,
    rtol: float,
    atol: float,
    max_steps: int,
    cg_rtol: float,
    cg_atol: float,
    cg_max_steps: int,
) -> tuple[Array, Array, Array]:
    dtype = R0.dtype
    n = R0.shape[0]
    i, j = edges[:, 0], edges[:, 1]
    degree = _node_sum(weights, i, n) + _node_sum(weights, j, n)
    # Unknowns only for the free nodes (not the anchor 0, not isolated ones): a zero
    # column in J would make LSMR's condition estimate infinite and stop it early.
    # Jacobi scaling d = y / sqrt(degree) preconditions the least-squares solve.
    deg_free = degree[free]
    scale = jnp.where(deg_free > 0, 1 / jnp.sqrt(jnp.where(deg_free > 0, deg_free, 1)), 0)
    scale = scale.astype(dtype)

    def increments(y):
        return jnp.zeros((n, 3), dtype).at[free].set(y * scale[:, None])

    sqrt_w = jnp.sqrt(weights)
    residual = geodesic_residual if cost == "geodesic" else chordal_residual
    fixed = (_bmm(_t(R0[i]), R0[j]), R_rel)

    def fn(y, args):
        d = increments(y)
        return residual(d[i], d[j], *args) * sqrt_w[:, None]

    # Inner solve: CG on the normal equations J^T J dy = -J^T r (lineax.Normal, matrix-
    # free). Its test is ||J^T (J dy + r)||_2 <= cg_rtol ||J^T r||_2 at the start of this
    # solve: once the gradient has shrunk by cg_rtol the step is 0 and Gauss-Newton stops.
    y0 = jnp.zeros((free.shape[0], 3), dtype)
    r0, vjp = jax.vjp(lambda y: fn(y, fixed), y0)
    g0 = _two_norm(vjp(r0))
    tiny = float(jnp.finfo(dtype).tiny)
    cg_tol = jnp.maximum(cg_rtol * g0, tiny) + cg_atol
    solver = optx.GaussNewton(
        rtol=rtol,
        atol=atol,
        linear_solver=lx.Normal(
            lx.CG(rtol=0.0, atol=cg_tol, norm=_two_norm, max_steps=cg_max_steps)
        ),
    )
    sol = optx.least_squares(fn, solver, y0, fixed, max_steps=max_steps, throw=False)
    R = so3.rplus(R0, increments(sol.value))
    return R, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]


def _kernel_weights(angle: Array, robust: str | None, scale: float, floor: float) -> Array:
    """IRLS weights rho'(a) / a of the robust kernel on the geodesic angles a (radians)."""
    if robust is None:
        return jnp.ones_like(angle)
    a = jnp.maximum(angle, floor)
    if robust == "l1":
        return floor / a
    if robust == "l_half":
        return (floor / a) ** 1.5
    if robust == "cauchy":
        return 1 / (1 + (angle / scale) ** 2)
    if robust == "geman_mcclure":
        return (scale**2 / (scale**2 + angle**2)) ** 2
    raise ValueError(f"unknown robust kernel {robust!r}: expected one of {ROBUST_KERNELS}")


_weights_jit = jax.jit(_kernel_weights, static_argnames=("robust",))
_median_jit = jax.jit(so3.geodesic_median)
_costs_jit = jax.jit(_costs)
_angles_jit = jax.jit(edge_angles)


def _pad_and_shard(edges, R_rel, weights, mesh):
    """Pad the edge arrays to a multiple of the mesh size and shard them along axis 0."""
    from jax.sharding import NamedSharding, PartitionSpec

    axis = mesh.axis_names[0]
    size = mesh.devices.size
    m = edges.shape[0]
    pad = (-m) % size
    if pad:
        # Zero-weight self-loops at node 0 with R = I: residual 0, no contribution.
        eye = jnp.broadcast_to(jnp.eye(3, dtype=R_rel.dtype), (pad, 3, 3))
        edges = jnp.concatenate([edges, jnp.zeros((pad, 2), edges.dtype)])
        R_rel = jnp.concatenate([R_rel, eye])
        weights = jnp.concatenate([weights, jnp.zeros((pad,), weights.dtype)])
    sharding = NamedSharding(mesh, PartitionSpec(axis))
    put = partial(jax.device_put, device=sharding)
    return put(edges), put(R_rel), put(weights)


def average_rotations(
    edges: ArrayLike,
    R_rel: ArrayLike,
    num_nodes: int,
    *,
    weights: ArrayLike | None = None,
    robust: str | None = None,
    robust_scale: float = np.deg2rad(5.0),
    l1_init: bool = True,
    l1_iterations: int = 10,
    irls_iterations: int = 20,
    irls_tol: float | None = None,
    cost: str = "geodesic",
    refine: bool = True,
    max_outer: int = 2,
    max_steps: int = 20,
    rtol: float | None = None,
    atol: float | None = None,
    init_rtol: float | None = None,
    cg_rtol: float | None = None,
    cg_max_steps: int = 2000,
    mesh: Any = None,
    R_init: ArrayLike | None = None,
    callback: Any = None,
) -> tuple[Array, dict[str, Any]]:
    r"""Absolute rotations from relative ones: chordal initialisation, then refinement.

    Minimises sum_k w_k rho(|log(R_k^T R_i^T R_j)|) over R in SO(3)^n (``cost=
    "geodesic"``, rho(a) = a^2 without ``robust``) or sum_k w_k ||R_i R_k - R_j||_F^2
    (``cost="chordal"``, the objective gtsam's Shonan averaging certifies), with the
    measurement convention R_rel[k] ≈ R_i^T R_j (g2o / gtsam between factors, R_i
    body-to-world). For world-to-camera rotations C_i with C_ij ≈ C_j C_i^T pass
    ``R_rel = C_ij^T`` and transpose the result.

    Stage 1 solves the relaxed linear problem min sum_k w_k ||X_i R_k - X_j||_F^2,
    X_0 = I, by preconditioned CG (matrix-free), and projects each X_i to SO(3).
    Stage 2 runs Gauss-Newton (optimistix, CG on the normal equations) on tangent
    increments R_i <- R_i exp(d_i), re-centred after every solve. With ``robust`` the
    outer loop is IRLS: weights w_k rho'(a_k)/a_k from the current angles a_k, first
    ``l1_iterations`` of the L1 kernel (if ``l1_init``), then ``irls_iterations`` of
    the chosen kernel, each stage ending when no rotation moves more than ``irls_tol``
    (radians) in a solve.

    Gauge: R[0] = I (node 0 is the anchor). Nodes without edges are left at I.

    Args:
        edges: (m, 2) integer node indices (i, j) in [0, num_nodes).
        R_rel: (m, 3, 3) measured relative rotations R_i^T R_j; its dtype (float32 or
            float64) is the compute dtype.
        num_nodes: n.
        weights: (m,) non-negative edge weights (default 1).
        robust: None, "l1", "cauchy", "geman_mcclure" or "l_half" (|a|^{1/2}).
        robust_scale: kernel scale c in radians (Cauchy, Geman-McClure); default 5 deg.
        l1_init: start the robust stage with L1 iterations (Chatterjee-Govindu).
        cost: "geodesic" or "chordal" residuals in stage 2.
        refine: run stage 2 (False: chordal initialisation only).
        max_outer: re-centred solves in the non-robust case (the loop stops at the first
            solve whose Gauss-Newton iteration ends on its tolerances).
        max_steps: Gauss-Newton steps per solve.
        rtol, atol: Gauss-Newton tolerances (default 1e-8 float64, 1e-5 float32).
        init_rtol: stage-1 CG tolerance, ||residual|| <= init_rtol ||rhs|| (default
            1e-10 float64, 1e-6 float32).
        cg_rtol: stage-2 CG tolerance on the gradient of the Gauss-Newton model,
            relative to the gradient at the start of each solve (default 1e-6
            float64, 1e-4 float32).
        cg_max_steps: CG iteration limit of each linear solve.
        mesh: a 1-D ``jax.sharding.Mesh``: the edge arrays are padded with zero-weight
            edges and sharded over its devices; node arrays are replicated.
        R_init: (n, 3, 3) starting rotations instead of the chordal initialisation.
        callback: called as ``callback(k, R)`` with the estimate after outer iteration
            k (k = 0: the initialisation), e.g. to record the error per iteration.

    Returns:
        R, (n, 3, 3) absolute rotations with R[0] = I, and ``info``: ``R_chordal``
        (stage-1 estimate), ``cg_converged``/``cg_steps`` (stage-1 CG), ``costs`` (a list
        of (geodesic, chordal) costs with the given weights, one per outer iteration,
        the first at the initialisation), ``converged`` and ``steps`` (whether optimistix
        reported success, and the Gauss-Newton steps, per solve), ``iterations``,
        ``weights`` (the final IRLS weights, (m,)), ``cost`` and ``chordal_cost``
        (final values), ``edge_devices`` (ids of the devices holding the edges).

    References:
        Martinec and Pajdla 2007, "Robust rotation and translation estimation in
        multiview reconstruction", CVPR. Carlone et al. 2015, "Initialization
        techniques for 3D SLAM", ICRA. Chatterjee and Govindu 2013, "Efficient and
        robust large-scale rotation averaging", ICCV; TPAMI 2017 (robust IRLS).
    """
    R_rel = jnp.asarray(R_rel)
    if R_rel.ndim != 3 or R_rel.shape[1:] != (3, 3):
        raise ValueError(f"average_rotations: expected R_rel of shape (m, 3, 3), got {R_rel.shape}")
    if not jnp.issubdtype(R_rel.dtype, jnp.floating) or R_rel.dtype.itemsize < 4:
        R_rel = R_rel.astype(jnp.float32 if R_rel.dtype.itemsize < 4 else float)
    dtype = R_rel.dtype
    edges = jnp.asarray(edges)
    m = R_rel.shape[0]
    if edges.shape != (m, 2) or not jnp.issubdtype(edges.dtype, jnp.integer):
        raise ValueError(
            f"average_rotations: expected integer edges of shape ({m}, 2), "
            f"got {edges.dtype} {edges.shape}"
        )
    if robust is not None and robust not in ROBUST_KERNELS:
        raise ValueError(f"unknown robust kernel {robust!r}: expected one of {ROBUST_KERNELS}")
    if cost not in ("geodesic", "chordal"):
        raise ValueError(f"unknown cost {cost!r}: expected 'geodesic' or 'chordal'")
    single = dtype == jnp.float32
    rtol = (1e-5 if single else 1e-8) if rtol is None else rtol
    atol = (1e-5 if single else 1e-8) if atol is None else atol
    init_rtol = (1e-6 if single else 1e-10) if init_rtol is None else init_rtol
    cg_rtol = (1e-4 if single else 1e-6) if cg_rtol is None else cg_rtol
    irls_tol = (1e-5 if single else 1e-7) if irls_tol is None else irls_tol
    base_w = jnp.ones((m,), dtype) if weights is None else jnp.asarray(weights).astype(dtype)
    if mesh is not None:
        edges, R_rel, base_w = _pad_and_shard(edges, R_rel, base_w, mesh)
        info_devices = sorted(d.id for d in R_rel.sharding.device_set)
    else:
        info_devices = sorted(d.id for d in R_rel.devices())
    connected = np.zeros(num_nodes, dtype=bool)
    connected[np.asarray(edges[:m]).ravel()] = True
    free = jnp.asarray(np.flatnonzero(connected & (np.arange(num_nodes) != 0)))

    info: dict[str, Any] = {}
    if R_init is None:
        R, cg_converged, cg_steps = _chordal_init(
            edges, R_rel, base_w, num_nodes, init_rtol, 0.0, cg_max_steps
        )
        info["cg_converged"], info["cg_steps"] = bool(cg_converged), int(cg_steps)
    else:
        R = jnp.asarray(R_init).astype(dtype)
    info["R_chordal"] = R
    costs = [tuple(float(c) for c in _costs_jit(R, edges, R_rel, base_w))]
    if callback is not None:
        callback(0, R)
    converged, steps = [], []
    w = base_w
    if refine:
        # Stages of (kernel, at most this many re-centred solves); each stage ends early
        # once a solve moves no rotation by more than irls_tol.
        if robust is None:
            stages = [(None, max_outer)]
        else:
            stages = [("l1", l1_iterations)] if l1_init and robust != "l1" else []
            stages += [(robust, irls_iterations)]
        floor = 1e-3 if single else 1e-6
        for kernel, iterations in stages:
            for _ in range(iterations):
                if robust is not None:
                    angle = _angles_jit(R, edges, R_rel)
                    w = base_w * _weights_jit(angle, kernel, robust_scale, floor)
                R_new, success, n_steps = _refine_solve(
                    R, edges, R_rel, w, free, cost, rtol, atol, max_steps,
                    cg_rtol, 0.0, cg_max_steps,
                )  # fmt: skip
                moved = float(jnp.max(so3.distance(R_new, R)))
                R = R_new
                converged.append(bool(success))
                steps.append(int(n_steps))
                costs.append(tuple(float(c) for c in _costs_jit(R, edges, R_rel, base_w)))
                if callback is not None:
                    callback(len(converged), R)
                if moved < irls_tol or (kernel is None and converged[-1]):
                    break  # converged: no move, or Gauss-Newton met its tolerances
    geo, chordal = costs[-1]
    info.update(
        costs=costs,
        converged=converged,
        steps=steps,
        iterations=len(converged),
        weights=w[:m],
        edge_devices=info_devices,
        cost=geo,
        chordal_cost=chordal,
    )
    return R, info


# ---------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------


def evaluate(R_est: ArrayLike, R_gt: ArrayLike) -> dict[str, Any]:
    """Angular error to ground truth after one global alignment, in degrees.

    Alignment: G = ``so3jax.geodesic_median`` (L1, Weiszfeld) of the per-node offsets
    R_gt_i R_est_i^T (robust to a minority of badly wrong nodes; a least-squares
    alignment can double the median error), then error_i = angle(G R_est_i, R_gt_i).

    Args:
        R_est, R_gt: (n, 3, 3) body-to-world rotations.

    Returns:
        ``mean_deg``, ``median_deg``, ``max_deg``, ``errors_deg`` ((n,) numpy) and
        ``alignment`` (3, 3).
    """
    R_est = jnp.asarray(R_est)
    R_gt = jnp.asarray(R_gt).astype(R_est.dtype)
    G = _median_jit(_bmm(R_gt, _t(R_est)))
    err = np.rad2deg(np.asarray(so3.distance(_bmm(jnp.broadcast_to(G, R_est.shape), R_est), R_gt)))
    return {
        "mean_deg": float(np.mean(err)),
        "median_deg": float(np.median(err)),
        "max_deg": float(np.max(err)),
        "errors_deg": err,
        "alignment": G,
    }


# ---------------------------------------------------------------------------
# Data: loaders for g2o / EDGE3 files, synthetic graphs
# ---------------------------------------------------------------------------


class PoseGraph(NamedTuple):
    """A pose graph read from a file: edge k joins nodes edges[k] = (i, j).

    ``R_rel[k]`` ≈ R_i^T R_j and ``t_rel[k]`` the translation of the measurement
    T_i^-1 T_j; ``node_ids`` the file's ids of the n nodes (index -> id);
    ``R_nodes`` the vertices' rotations (n, 3, 3), or None if the file has none.
    """

    edges: np.ndarray
    R_rel: np.ndarray
    t_rel: np.ndarray
    num_nodes: int
    node_ids: np.ndarray
    R_nodes: np.ndarray | None


def _quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    wxyz = np.stack([q[..., 3], q[..., 0], q[..., 1], q[..., 2]], axis=-1)
    return np.asarray(so3.quat.to_matrix(so3.quat.normalize(jnp.asarray(wxyz))))


def ypr_to_matrix(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """EDGE3/VERTEX3 angles (gtsam's ``Rot3::Ypr``): R = Rz(yaw) Ry(pitch) Rx(roll)."""
    R = so3.compose(
        so3.rz(jnp.asarray(yaw)), so3.compose(so3.ry(jnp.asarray(pitch)), so3.rx(jnp.asarray(roll)))
    )
    return np.asarray(R)


_FORMATS = {
    # tag: (number of fields after the tag, minimum), kind
    "VERTEX_SE3:QUAT": (8, "vertex_quat"),
    "EDGE_SE3:QUAT": (9, "edge_quat"),
    "VERTEX3": (7, "vertex_ypr"),
    "EDGE3": (8, "edge_ypr"),
}
_IGNORED = {"FIX"}


def load_pose_graph(path: str | os.PathLike) -> PoseGraph:
    """Read a 3D pose graph: g2o ``VERTEX_SE3:QUAT``/``EDGE_SE3:QUAT`` or ``VERTEX3``/``EDGE3``.

    Lines: ``EDGE_SE3:QUAT i j x y z qx qy qz qw [21 information entries]``,
    ``VERTEX_SE3:QUAT id x y z qx qy qz qw``, ``EDGE3 i j x y z roll pitch yaw [21]``,
    ``VERTEX3 id x y z roll pitch yaw``; the EDGE3 angles give
    R = Rz(yaw) Ry(pitch) Rx(roll) (gtsam's ``Rot3::Ypr``). Edges measure T_i^-1 T_j.
    Blank lines, ``#`` comments and ``FIX`` lines are skipped. Node ids are mapped to
    indices 0..n-1 in increasing id order.

    Raises:
        ValueError naming the file and line for an unknown tag, a short line or a
        field that is not a number.
    """
    vertices: dict[int, np.ndarray] = {}
    edge_ids, edge_vals, edge_kinds = [], [], []
    with open(path) as f:
        for lineno, line in enumerate(f, start=1):
            fields = line.split()
            if not fields or fields[0].startswith("#") or fields[0] in _IGNORED:
                continue
            tag = fields[0]
            where = f"{path}:{lineno}"
            if tag not in _FORMATS:
                raise ValueError(
                    f"{where}: unknown tag {tag!r} (expected one of {', '.join(_FORMATS)})"
                )
            count, kind = _FORMATS[tag]
            if len(fields) - 1 < count:
                raise ValueError(
                    f"{where}: {tag} needs {count} fields, got {len(fields) - 1}: {line.strip()!r}"
                )
            n_ids = 1 if kind.startswith("vertex") else 2
            try:
                ids = [int(s) for s in fields[1 : 1 + n_ids]]
                vals = np.array([float(s) for s in fields[1 + n_ids : 1 + count]])
            except ValueError as err:
                raise ValueError(
                    f"{where}: {tag} has a field that is not a number ({err})"
                ) from None
            if not np.all(np.isfinite(vals)):
                raise ValueError(f"{where}: {tag} has a non-finite value")
            if kind.startswith("vertex"):
                vertices[ids[0]] = (kind, vals)
            else:
                edge_ids.append(ids)
                edge_vals.append(vals)
                edge_kinds.append(kind)
    if not edge_ids:
        raise ValueError(f"{path}: no edges (EDGE_SE3:QUAT or EDGE3 lines) found")
    ids = np.array(edge_ids, dtype=np.int64)
    node_ids = np.union1d(np.unique(ids), np.array(sorted(vertices), dtype=np.int64))
    edges = np.searchsorted(node_ids, ids)
    vals = np.stack(edge_vals)
    kinds = np.array(edge_kinds)
    R_rel = np.empty((len(vals), 3, 3))
    quat = kinds == "edge_quat"
    if quat.any():
        R_rel[quat] = _quat_xyzw_to_matrix(vals[quat, 3:7])
    if (~quat).any():
        v = vals[~quat]
        R_rel[~quat] = ypr_to_matrix(v[:, 3], v[:, 4], v[:, 5])
    R_nodes = None
    if vertices:
        R_nodes = np.tile(np.eye(3), (len(node_ids), 1, 1))
        for vid, (kind, vv) in vertices.items():
            k = np.searchsorted(node_ids, vid)
            if kind == "vertex_quat":
                R_nodes[k] = _quat_xyzw_to_matrix(vv[3:7])
            else:
                R_nodes[k] = ypr_to_matrix(vv[3], vv[4], vv[5])
    return PoseGraph(edges, R_rel, vals[:, :3], len(node_ids), node_ids, R_nodes)


def chain_rotations(edges: np.ndarray, R_rel: np.ndarray, num_nodes: int) -> np.ndarray:
    """Compose the measurements along a breadth-first spanning tree from node 0.

    R_0 = I, then R_j = R_i R_ij (or R_i = R_j R_ij^T against the edge direction), each
    edge used in file order. For noise-free edges this is the ground truth.

    Returns:
        (n, 3, 3) rotations; nodes not reached from 0 are NaN.
    """
    edges = np.asarray(edges)
    R_rel = np.asarray(R_rel, dtype=np.float64)
    adjacency: list[list[tuple[int, int, bool]]] = [[] for _ in range(num_nodes)]
    for k, (i, j) in enumerate(edges):
        adjacency[i].append((j, k, True))
        adjacency[j].append((i, k, False))
    R = np.full((num_nodes, 3, 3), np.nan)
    R[0] = np.eye(3)
    seen = np.zeros(num_nodes, dtype=bool)
    seen[0] = True
    queue = deque([0])
    while queue:
        a = queue.popleft()
        for b, k, forward in adjacency[a]:
            if not seen[b]:
                R[b] = R[a] @ (R_rel[k] if forward else R_rel[k].T)
                seen[b] = True
                queue.append(b)
    return R


def synthetic_graph(
    num_nodes: int,
    degree: float = 6.0,
    noise_deg: float = 5.0,
    outlier_fraction: float = 0.0,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """A random graph with known rotations, noisy measurements and outliers (numpy, float64).

    Nodes: Haar-random rotations. Edges: a chain (i, i+1) plus random pairs up to
    ``degree * n / 2`` edges. Measurements R_i^T R_j exp(e) with e ~ N(0, s^2 I_3),
    s = noise_deg / sqrt(3) (so the rms noise angle is noise_deg); a fraction
    ``outlier_fraction`` of the edges (exactly, rounded; chain included) is replaced by Haar-random
    rotations.

    Returns:
        ``edges`` (m, 2), ``R_rel`` (m, 3, 3), ``R_true`` (n, 3, 3), ``outlier`` (m,) bool.
    """
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    R_true = Rotation.random(num_nodes, random_state=rng).as_matrix()
    m = max(int(degree * num_nodes / 2), num_nodes - 1)
    chain = np.stack([np.arange(num_nodes - 1), np.arange(1, num_nodes)], axis=1)
    extra = rng.integers(0, num_nodes, size=(2 * (m - len(chain)) + 16, 2))
    extra = extra[extra[:, 0] != extra[:, 1]][: m - len(chain)]
    edges = np.concatenate([chain, extra]).astype(np.int64)
    i, j = edges[:, 0], edges[:, 1]
    R_rel = np.swapaxes(R_true[i], -1, -2) @ R_true[j]
    if noise_deg > 0:
        e = rng.normal(scale=np.deg2rad(noise_deg) / np.sqrt(3), size=(len(edges), 3))
        R_rel = R_rel @ Rotation.from_rotvec(e).as_matrix()
    outlier = np.zeros(len(edges), dtype=bool)
    outlier[rng.permutation(len(edges))[: round(outlier_fraction * len(edges))]] = True
    if outlier.any():
        R_rel[outlier] = Rotation.random(int(outlier.sum()), random_state=rng).as_matrix()
    return {"edges": edges, "R_rel": R_rel, "R_true": R_true, "outlier": outlier}


def gtsam_data_file(name: str) -> str | None:
    """Path of a file in the gtsam wheel's data folder, or None without gtsam."""
    try:
        import gtsam
    except ImportError:
        return None
    return gtsam.findExampleDataFile(name)


def gtsam_chordal(path: str) -> np.ndarray:
    """gtsam ``InitializePose3.computeOrientationsChordal`` with a prior on node 0."""
    import gtsam

    graph, _ = gtsam.readG2o(path, True)
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    pose_graph = gtsam.InitializePose3.buildPose3graph(graph)
    values = gtsam.InitializePose3.computeOrientationsChordal(pose_graph)
    keys = sorted(values.keys())
    return np.stack([values.atRot3(k).matrix() for k in keys])


# ---------------------------------------------------------------------------
# Demo
# ---------------------------------------------------------------------------


def _timed(fn, *args, **kwargs):
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    jax.block_until_ready(out[0])
    return out, time.perf_counter() - start


def main() -> None:
    jax.config.update("jax_enable_x64", True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    path = gtsam_data_file("sphere2500.txt")
    if path is None:
        print("gtsam is not installed: skipping sphere2500 (pip install gtsam)")
        axes[0].set_title("sphere2500: gtsam not installed")
    else:
        graph = load_pose_graph(path)
        truth = load_pose_graph(gtsam_data_file("sphere2500_groundtruth.txt"))
        R_gt = chain_rotations(truth.edges, truth.R_rel, truth.num_nodes)
        print(f"sphere2500: {graph.num_nodes} poses, {len(graph.edges)} edges")
        args = (graph.edges, graph.R_rel, graph.num_nodes)
        (R, info), t_solve = _timed(average_rotations, *args, cost="chordal")
        ours = evaluate(R, R_gt)
        chordal = evaluate(info["R_chordal"], R_gt)
        start = time.perf_counter()
        R_gtsam = gtsam_chordal(path)
        t_gtsam = time.perf_counter() - start
        theirs = evaluate(R_gtsam, R_gt)
        print("  alignment: L1 median of the offsets; errors in degrees (mean / median)")
        print(f"  so3jax chordal init    {chordal['mean_deg']:.3f} / {chordal['median_deg']:.3f}")
        print(
            f"  so3jax refined         {ours['mean_deg']:.3f} / {ours['median_deg']:.3f}"
            f"   chordal cost {info['chordal_cost']:.4f}  {t_solve:.2f} s with compile"
            " (benchmarks/bench_rotation_averaging.py times it apart)"
        )
        print(
            f"  gtsam InitializePose3  {theirs['mean_deg']:.3f} / {theirs['median_deg']:.3f}"
            f"   {t_gtsam:.2f} s"
        )
        bins = np.linspace(0, max(ours["errors_deg"].max(), theirs["errors_deg"].max()), 40)
        axes[0].hist(theirs["errors_deg"], bins, alpha=0.6, label="gtsam chordal")
        axes[0].hist(ours["errors_deg"], bins, alpha=0.6, label="so3jax refined")
        axes[0].set_xlabel("error to ground truth (deg)")
        axes[0].set_ylabel("poses")
        axes[0].set_title("sphere2500")
        axes[0].legend()

    data = synthetic_graph(300, degree=10, noise_deg=5.0, outlier_fraction=0.2, seed=1)
    print("synthetic: 300 nodes, mean degree 10, 5 deg noise, 20% outliers")
    args = (data["edges"], data["R_rel"], 300)
    for robust in (None, "geman_mcclure"):
        history = []

        def record(k, R_k, history=history):
            history.append(evaluate(R_k, data["R_true"])["median_deg"])

        (R, info), t = _timed(average_rotations, *args, robust=robust, callback=record)
        res = evaluate(R, data["R_true"])
        name = robust or "least squares"
        print(
            f"  {name:14s} {res['mean_deg']:.3f} / {res['median_deg']:.3f} deg,"
            f" {info['iterations']} solves, {t:.2f} s (with compile)"
        )
        axes[1].semilogy(history, "o-", label=name)
    axes[1].axhline(5.0, color="gray", ls=":", label="edge noise (rms)")
    axes[1].set_xlabel("outer iteration (0 = chordal init; robust: 10 L1, then GM)")
    axes[1].set_ylabel("median error to ground truth (deg)")
    axes[1].set_title("synthetic, 20% outliers")
    axes[1].legend()
    fig.tight_layout()
    out = os.path.join(os.path.dirname(os.path.abspath(__file__)), "figures")
    os.makedirs(out, exist_ok=True)
    fig.savefig(os.path.join(out, "rotation_averaging.png"), dpi=110)
    print(f"wrote {os.path.join(out, 'rotation_averaging.png')}")


if __name__ == "__main__":
    sys.exit(main())
