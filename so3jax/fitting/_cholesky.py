"""A lineax Cholesky solver whose small systems are unrolled into elementwise operations.

``lineax.Cholesky`` calls LAPACK once per matrix; under ``jax.vmap`` of a pose solve that
is thousands of calls on 6x6 matrices per iteration, where the call overhead is most of
the time. Unrolling the factorisation and the two triangular solves over the (static)
matrix size turns them into a few dozen elementwise operations on the whole batch,
which XLA fuses and vectorises. Without pivoting, like LAPACK's ``potrf``: a
non-positive pivot gives NaN, never a wrong finite answer. Larger systems go to LAPACK
as in ``lineax.Cholesky``.
"""

from __future__ import annotations

from typing import Any

import jax.flatten_util as jfu
import jax.numpy as jnp
import jax.scipy as jsp
import lineax as lx
from jax import Array

# The unrolled program has about k^3 / 6 operations: beyond this size, LAPACK.
MAX_UNROLLED = 16


def factor(A: Array) -> list[list[Array]]:
    """Lower-triangular L with L L^T = A, as a ragged list of scalars."""
    k = A.shape[-1]
    L: list[list[Array]] = []
    for i in range(k):
        row = []
        for j in range(i + 1):
            other = row if j == i else L[j]
            s = A[i, j] - sum(row[p] * other[p] for p in range(j))
            row.append(jnp.sqrt(s) if i == j else s / L[j][j])
        L.append(row)
    return L


def _solve(L: list[list[Array]], b: Array) -> Array:
    k = len(L)
    y: list[Array] = []
    for i in range(k):
        y.append((b[i] - sum(L[i][p] * y[p] for p in range(i))) / L[i][i])
    x: list[Array] = [jnp.zeros(())] * k
    for i in reversed(range(k)):
        x[i] = (y[i] - sum(L[p][i] * x[p] for p in range(i + 1, k))) / L[i][i]
    return jnp.stack(x)


class DenseCholesky(lx.AbstractLinearSolver):
    """Cholesky for positive definite operators: unrolled up to 16 unknowns, LAPACK above."""

    def init(self, operator: lx.AbstractLinearOperator, options: dict[str, Any]):
        del options
        if not lx.is_positive_semidefinite(operator):
            raise ValueError("DenseCholesky needs a positive (semi)definite operator")
        matrix = operator.as_matrix()
        k = matrix.shape[0]
        if matrix.shape != (k, k):
            raise ValueError(f"DenseCholesky: expected a square matrix, got shape {matrix.shape}")
        if k > MAX_UNROLLED:
            return jnp.linalg.cholesky(matrix)
        L = factor(matrix)
        zero = jnp.zeros_like(L[0][0])
        entries = [L[i][j] if j <= i else zero for i in range(k) for j in range(k)]
        return jnp.stack(entries).reshape(k, k)

    def compute(self, state: Array, vector, options: dict[str, Any]):
        del options
        flat, unflatten = jfu.ravel_pytree(vector)
        k = state.shape[0]
        if k > MAX_UNROLLED:
            y = jsp.linalg.solve_triangular(state, flat, lower=True)
            x = jsp.linalg.solve_triangular(state, y, lower=True, trans="T")
        else:
            x = _solve([[state[i, j] for j in range(i + 1)] for i in range(k)], flat)
        return unflatten(x), lx.RESULTS.successful, {}

    def transpose(self, state: Array, options: dict[str, Any]):
        return state, options

    def conj(self, state: Array, options: dict[str, Any]):
        return state, options

    def assume_full_rank(self):
        return True
