r"""Nearest rotation to a 3x3 matrix without an SVD: Horn's quaternion method in closed form.

The rotation R maximising tr(R^T M) is R(q) for q the eigenvector of the largest
eigenvalue of the symmetric 4x4 matrix K(M) with q^T K q = tr(R(q)^T M) (Horn 1987,
"Closed-form solution of absolute orientation using unit quaternions", JOSA A 4(4);
the determinant is right by construction, reflected inputs included). Here:

- The largest eigenvalue is the largest root of det(K - l I) = l^4 - 2 |M|^2 l^2 -
  8 det(M) l + det(K), found by Newton's method from the upper bound
  sqrt(|M|^2 + 2 sqrt(3) |cof M|) >= s1 + s2 + s3, from which it descends monotonically.
- The eigenvector is the column of adj(K - l I) with the largest diagonal entry (one
  step of inverse iteration, exact at the root), chosen branchlessly as in Shepperd's
  method; the scale of q is free (``to_matrix_raw`` divides by |q|^2).
- Rank 1 (M = s u v^T, every R with R v = u optimal): the top eigenvalue is double and
  the adjugate vanishes, but then K + s I = 2 s P_top, and its largest column is one of
  the optimal quaternions. M = 0 gives the identity.

Every step is arithmetic on the nine entries, so XLA vectorises it over the batch.
The derivative is that of the polar factor (custom JVP below), finite at rotations.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from ._numerics import eps
from ._quat_raw import largest, pick, to_matrix_raw
from ._skew import hat_raw

# Newton steps from the upper bound: 12 reach the root to rounding on 2e4 Gaussian
# matrices in float64 (fewer in float32); near rotations need 1 or 2.
_NEWTON_STEPS = 12


def _det3(a, b, c, d, e, f, g, h, i):
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def _minor(A, r: int, s: int):
    """Determinant of the 3x3 submatrix of the 4x4 A without row r and column s."""
    rows = [x for x in range(4) if x != r]
    cols = [x for x in range(4) if x != s]
    return _det3(*(A[x][y] for x in rows for y in cols))


def _det4(A):
    """Laplace expansion along the first two rows (12 two-by-two minors)."""
    top = [A[0][p] * A[1][q] - A[0][q] * A[1][p] for p, q in _PAIRS]
    bottom = [A[2][p] * A[3][q] - A[2][q] * A[3][p] for p, q in _PAIRS]
    # Complementary pairs: (0,1)-(2,3), (0,2)-(1,3), (0,3)-(1,2), with the signs.
    return (
        top[0] * bottom[5]
        - top[1] * bottom[4]
        + top[2] * bottom[3]
        + top[3] * bottom[2]
        - top[4] * bottom[1]
        + top[5] * bottom[0]
    )


_PAIRS = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]


def _horn_quaternion(M: Array) -> Array:
    (a, b, c), (d, e, f), (g, h, i) = ([M[..., r, s] for s in range(3)] for r in range(3))
    K = [
        [a + e + i, h - f, c - g, d - b],
        [h - f, a - e - i, b + d, c + g],
        [c - g, b + d, e - a - i, f + h],
        [d - b, c + g, f + h, i - a - e],
    ]
    fro_sq = a * a + b * b + c * c + d * d + e * e + f * f + g * g + h * h + i * i
    cofactors = [e * i - f * h, d * i - f * g, d * h - e * g, b * i - c * h, a * i - c * g]
    cofactors += [a * h - b * g, b * f - c * e, a * f - c * d, a * e - b * d]
    cof_sq = sum(x * x for x in cofactors)
    c1 = -8.0 * _det3(a, b, c, d, e, f, g, h, i)
    c2 = -2.0 * fro_sq
    c0 = _det4(K)
    # (s1 + s2 + s3)^2 = |M|^2 + 2 (s1 s2 + s1 s3 + s2 s3) <= |M|^2 + 2 sqrt(3) |cof M|.
    lam = jnp.sqrt(fro_sq + 2.0 * jnp.sqrt(3.0 * cof_sq))
    for _ in range(_NEWTON_STEPS):
        lam_sq = lam * lam
        p = (lam_sq + c2) * lam_sq + c1 * lam + c0
        dp = (4.0 * lam_sq + 2.0 * c2) * lam + c1
        lam = lam - p / jnp.where(dp == 0, 1.0, dp)
    shifted = [[K[r][s] - lam if r == s else K[r][s] for s in range(4)] for r in range(4)]
    diagonal = [_minor(shifted, k, k) for k in range(4)]  # all <= 0 (K - lam I <= 0)
    keys = [-x for x in diagonal]
    choice = largest(keys)
    # Column k of adj(K - lam I): entry j is (-1)^(j + k) minor(k, j).
    generic = [
        pick(choice, *(_minor(shifted, k, j) * (-1.0) ** (j + k) for k in range(4)))
        for j in range(4)
    ]
    # Rank 1: the largest column of K + lam I (K's diagonal + lam is >= 0 there).
    lifted = [K[k][k] + lam for k in range(4)]
    lifted_choice = largest(lifted)
    line = [
        pick(lifted_choice, *(K[k][j] + (lam if j == k else 0.0) for k in range(4)))
        for j in range(4)
    ]
    rank1 = pick(choice, *keys) <= (1e3 * eps(M)) * lam * lam * lam
    q = [jnp.where(rank1, line_j, gen_j) for line_j, gen_j in zip(line, generic, strict=True)]
    zero = fro_sq == 0
    q[0] = jnp.where(zero, 1.0, q[0])
    return jnp.stack(q, axis=-1)


def _unit_scale(M: Array, *others: Array) -> tuple[Array, ...]:
    """M (and ``others``) divided by M's largest |entry| (zero M unchanged; Inf or NaN
    give NaN): the closed form's quartic and cubic terms neither overflow nor
    underflow, and the answer does not depend on a positive scale. Two divisions by
    sqrt(top): XLA turns a division into a product with the reciprocal, which flushes
    to zero (a denormal) for top above 2^126 in float32."""
    root = jnp.sqrt(jnp.max(jnp.abs(M), axis=(-1, -2), keepdims=True))
    root = jnp.where(root == 0, 1, root)
    return tuple(X / root / root for X in (M, *others))


@jax.custom_jvp
def project_raw(M: Array) -> Array:
    """argmax over rotations R of tr(R^T M), for M of shape (..., 3, 3)."""
    return to_matrix_raw(_horn_quaternion(*_unit_scale(M)))


@project_raw.defjvp
def _project_jvp(primals, tangents):
    # M = R S with S = R^T M symmetric; dR = R [w]x with [w]x S + S [w]x the skew part
    # of R^T dM, i.e. (tr(S) I - S) w = vee(R^T dM - dM^T R). tr(S) I - S has the
    # eigenvalues s_i + s_j, so the derivative is finite at rotations (all s = 1) and
    # singular only where the problem is (s_2 + det s_3 = 0).
    (M,), (dM,) = primals, tangents
    # R(M) = R(M / c) for c > 0, so dR(M)[dM] = dR(M / c)[dM / c]: with c the largest
    # |entry| the products below stay in range.
    M, dM = _unit_scale(M, dM)
    R = project_raw(M)
    Rt = jnp.swapaxes(R, -1, -2)
    S = Rt @ M
    S = 0.5 * (S + jnp.swapaxes(S, -1, -2))
    X = Rt @ dM
    B = X - jnp.swapaxes(X, -1, -2)
    rhs = jnp.stack([B[..., 2, 1], B[..., 0, 2], B[..., 1, 0]], axis=-1)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=M.dtype), S.shape)
    T = jnp.trace(S, axis1=-2, axis2=-1)[..., None, None] * eye - S
    # T is symmetric: T^-1 = adj(T) / det(T), adj(T) from the cross products of its rows.
    t0, t1, t2 = T[..., 0, :], T[..., 1, :], T[..., 2, :]
    adj = jnp.stack([jnp.cross(t1, t2), jnp.cross(t2, t0), jnp.cross(t0, t1)], axis=-1)
    det = jnp.sum(t0 * jnp.cross(t1, t2), axis=-1)
    w = jnp.einsum("...ij,...j->...i", adj, rhs) / det[..., None]
    return R, R @ hat_raw(w)
