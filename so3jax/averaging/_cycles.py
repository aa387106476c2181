r"""Cycle consistency: how corrupted each edge looks from the triangles it closes.

For a triangle (i, j, l) of the view graph, the measurements compose to
C = R_ij R_jl R_li ≈ I (R_ab ≈ R_a^T R_b), whatever the unknown rotations are: the
angle of C measures the noise of the three edges, and is typically large when one of
them is an outlier. Cycle-edge message passing (CEMP) turns these angles into one
corruption estimate s_k per edge by reweighting each edge's triangles by how clean
their other two edges look, with a sharpening parameter beta:

    s_k <- sum_t w_t d_t / sum_t w_t,   w_t = exp(-beta (s_a + s_b)),

d_t the angle / pi of triangle t of edge k and a, b its other two edges, starting from
the plain mean (beta = 0) and increasing beta geometrically (Shi and Lerman).

Triangles are found without enumerating them all: for edge (i, j) the first ``samples``
neighbours l of i (in edge order) are tried, and (i, j, l) is a triangle if (j, l) is an
edge, looked up by binary search in the sorted edge keys. Everything is traceable with
static shapes (m x samples candidates), so it runs under ``jit`` and ``vmap``.

References:
    Lerman and Shi, "Robust group synchronization via cycle-edge message passing",
    Foundations of Computational Mathematics 22 (2022). Shi and Lerman, "Message
    passing least squares framework and its application to rotation synchronization",
    ICML 2020.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

import so3jax as so3

_CONJUGATE = (1.0, -1.0, -1.0, -1.0)


class Triangles(NamedTuple):
    """Candidate triangles of every edge: for edge k and slot s, the other two edges
    ``near[k, s]`` (i, l) and ``far[k, s]`` (j, l), whether each is stored reversed, and
    ``valid[k, s]`` whether the slot holds a triangle at all; shapes (m, samples)."""

    near: Array
    far: Array
    near_flip: Array
    far_flip: Array
    valid: Array


def _lexicographic_search(lo: Array, hi: Array, a: Array, b: Array) -> Array:
    """Leftmost insertion index of the pairs (a, b) in the sorted pairs (lo, hi):
    a binary search on two int32 keys (lo * n + hi would overflow int32 for n > 46340)."""
    m = lo.shape[0]
    left = jnp.zeros(a.shape, jnp.int32)
    right = jnp.full(a.shape, m, jnp.int32)

    def body(_, bounds):
        left, right = bounds
        mid = (left + right) // 2
        at = jnp.minimum(mid, m - 1)
        below = (lo[at] < a) | ((lo[at] == a) & (hi[at] < b))
        go_right = below & (left < right)
        return jnp.where(go_right, mid + 1, left), jnp.where(go_right | (left >= right), right, mid)

    steps = max(1, int(m).bit_length() + 1)
    left, _ = jax.lax.fori_loop(0, steps, body, (left, right))
    return left


def sampled_triangles(edges: Array, num_nodes: int, samples: int) -> Triangles:
    """Triangles through each edge (i, j) with a third node among i's first neighbours."""
    m = edges.shape[0]
    i, j = edges[:, 0], edges[:, 1]
    # Directed incidence sorted by source: node a's neighbours are a contiguous run.
    source = jnp.concatenate([i, j])
    target = jnp.concatenate([j, i])
    edge_id = jnp.concatenate([jnp.arange(m, dtype=jnp.int32), jnp.arange(m, dtype=jnp.int32)])
    reversed_ = jnp.concatenate([jnp.zeros(m, bool), jnp.ones(m, bool)])
    order = jnp.argsort(source, stable=True)
    source, target, edge_id, reversed_ = (
        source[order],
        target[order],
        edge_id[order],
        reversed_[order],
    )
    start = jnp.searchsorted(source, jnp.arange(num_nodes, dtype=jnp.int32), side="left")
    degree = jnp.searchsorted(source, jnp.arange(num_nodes, dtype=jnp.int32), side="right") - start
    # Slot s of edge (i, j): the s-th neighbour l of i.
    slot = jnp.arange(samples, dtype=jnp.int32)[None, :]
    deg_i = degree[i][:, None]
    pos = start[i][:, None] + jnp.minimum(slot, jnp.maximum(deg_i - 1, 0))
    l = target[pos]
    near, near_flip = edge_id[pos], reversed_[pos]  # edge (i, l) as stored
    # Is (j, l) an edge? Undirected pairs (min, max), sorted once, binary-searched.
    lo, hi = jnp.minimum(i, j).astype(jnp.int32), jnp.maximum(i, j).astype(jnp.int32)
    key_order = jnp.lexsort((hi, lo)).astype(jnp.int32)
    lo_sorted, hi_sorted = lo[key_order], hi[key_order]
    jj = jnp.broadcast_to(j[:, None], l.shape)
    a, b = jnp.minimum(jj, l).astype(jnp.int32), jnp.maximum(jj, l).astype(jnp.int32)
    hit = jnp.clip(_lexicographic_search(lo_sorted, hi_sorted, a, b), 0, m - 1)
    far = key_order[hit]
    found = (lo_sorted[hit] == a) & (hi_sorted[hit] == b)
    # Edge far = (j, l) is stored reversed when its first node is l.
    far_flip = edges[far, 0] != jj
    valid = (slot < deg_i) & (l != jj) & found & (far != jnp.arange(m, dtype=jnp.int32)[:, None])
    return Triangles(near, far, near_flip, far_flip, valid)


def cycle_angles(R_rel: Array, tri: Triangles) -> Array:
    """The angle / pi of every candidate triangle, (m, samples); 0 where not valid.

    Quaternions (4 numbers an edge instead of 9) in float32: the scores need only a few
    digits, and the candidates are the memory-heavy part."""
    q = so3.quat.from_matrix(R_rel.astype(jnp.float32))  # (m, 4)
    shape = tri.near.shape + (4,)
    conj = jnp.broadcast_to(jnp.asarray(_CONJUGATE, jnp.float32), shape)
    one = jnp.ones(shape, jnp.float32)
    q_ij = jnp.broadcast_to(q[:, None, :], shape)
    q_il = q[tri.near] * jnp.where(tri.near_flip[..., None], conj, one)  # R_il
    q_jl = q[tri.far] * jnp.where(tri.far_flip[..., None], conj, one)  # R_jl
    # C = R_ij R_jl R_li, R_li = R_il^T.
    C = so3.quat.multiply(so3.quat.multiply(q_ij, q_jl), q_il * conj)
    angle = 2 * jnp.arctan2(jnp.linalg.norm(C[..., 1:], axis=-1), jnp.abs(C[..., 0]))
    return jnp.where(tri.valid, angle / jnp.pi, 0)


def cemp_scores(
    R_rel: Array, tri: Triangles, iterations: int = 10, beta0: float = 1.0, growth: float = 1.5
) -> tuple[Array, Array]:
    """Corruption estimates s_k in [0, 1] (angle / pi) of every edge, and whether the edge
    closes any triangle (edges without one keep s = 0: no evidence against them)."""
    d = cycle_angles(R_rel, tri)
    valid = tri.valid.astype(d.dtype)
    count = jnp.sum(valid, axis=1)
    has = count > 0
    s = jnp.sum(d, axis=1) / jnp.maximum(count, 1)

    def body(t, s):
        beta = beta0 * growth**t
        logw = -beta * (s[tri.near] + s[tri.far])
        # Subtract the row maximum before exp: a row of large betas must not underflow.
        logw = jnp.where(tri.valid, logw, -jnp.inf)
        top = jnp.max(logw, axis=1, keepdims=True)
        w = jnp.where(tri.valid, jnp.exp(logw - jnp.where(jnp.isfinite(top), top, 0)), 0)
        new = jnp.sum(w * d, axis=1) / jnp.maximum(jnp.sum(w, axis=1), jnp.finfo(d.dtype).tiny)
        return jnp.where(has, new, 0)

    s = jax.lax.fori_loop(0, iterations, body, jnp.where(has, s, 0))
    return s, has
