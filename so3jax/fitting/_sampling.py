r"""The hypothesise-and-score loop of RANSAC over a batch of problems, with pooled work.

Each problem draws its minimal samples in rounds of ``samples`` and stops once the
samples drawn reach log(1 - confidence) / log(1 - w^3) (w: the inlier ratio of its best
hypothesis so far) or the cap. A ``jax.vmap`` of that loop would run every problem for as
many rounds as the slowest one needs (about twice the mean at 80% outliers and a batch of
1,000). Here each iteration instead shares a fixed budget of rounds, one per problem,
among the problems still going: when most have stopped, the others get several rounds
at once. Round c of a problem always draws from ``fold_in(key, c)``, and the rounds
handed out in one iteration are replayed in order with the sequential stopping rule
(segmented scans), so each problem's result is that of its own sequential loop: it does
not depend on the rest of the batch.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import Array


def distinct_triples(key: Array, n: int, count: int) -> Array:
    """``count`` uniform samples of three distinct indices in [0, n), shape (count, 3)."""
    k0, k1, k2 = jax.random.split(key, 3)
    i = jax.random.randint(k0, (count,), 0, n)
    j = jax.random.randint(k1, (count,), 0, n - 1)
    k = jax.random.randint(k2, (count,), 0, n - 2)
    j = jnp.where(j >= i, j + 1, j)
    lo, hi = jnp.minimum(i, j), jnp.maximum(i, j)
    k = jnp.where(k >= lo, k + 1, k)
    k = jnp.where(k >= hi, k + 1, k)
    return jnp.stack([i, j, k], axis=-1)


def required_samples(count: Array, n: int, confidence: Array) -> Array:
    """Samples needed to draw an all-inlier triple with probability ``confidence``, for
    an inlier ratio count / n (inf for no inliers, 0 for all)."""
    w = count.astype(confidence.dtype) / n
    p = w * w * w
    log_miss = jnp.log1p(-jnp.where(p < 1, p, 0))
    needed = jnp.log1p(-confidence) / jnp.where(p > 0, log_miss, -1)
    return jnp.where(p > 0, jnp.where(p < 1, needed, 0), jnp.inf)


def _segmented_scan(combine: Callable, flags: Array, values: tuple) -> tuple:
    """Inclusive scan of ``combine`` that restarts where ``flags`` is True."""

    def op(a, b):
        fa, va = a
        fb, vb = b
        merged = combine(va, vb)
        return fa | fb, tuple(jnp.where(fb, y, m) for y, m in zip(vb, merged, strict=True))

    return jax.lax.associative_scan(op, (flags, values))[1]


def _lower(a: tuple, b: tuple) -> tuple:
    """The (cost, count, slot) of lower cost; the earlier one on ties."""
    take = b[0] < a[0]
    return tuple(jnp.where(take, y, x) for x, y in zip(a, b, strict=True))


def pooled_search(
    keys: Array,
    data: tuple[Array, ...],
    round_best: Callable[..., tuple[Array, Array, Array, Array]],
    n: int,
    confidence: Array,
    samples: int,
    max_rounds: Array,
) -> tuple[Array, Array, Array]:
    """(R, t) of the lowest MSAC cost each problem finds, and its samples drawn.

    ``round_best(idx, *problem) -> (cost, count, R, t)``: the best hypothesis of one
    round of minimal samples ``idx`` (samples, 3) of one problem (cost inf if none)."""
    size = keys.shape[0]
    slots = jnp.arange(size, dtype=jnp.int32)

    def wants(rounds, count):
        drawn = (rounds * samples).astype(confidence.dtype)
        return (rounds < max_rounds) & (drawn < required_samples(count, n, confidence))

    def cond(state):
        return jnp.any(state[0])

    def body(state):
        going, rounds, best_cost, best_count, best_R, best_t = state
        active = jnp.sum(going, dtype=jnp.int32)
        (order,) = jnp.nonzero(going, size=size, fill_value=0)
        # Slot s: round s // active (in this iteration) of the (s % active)-th problem.
        # (Under an outer vmap the body also runs for batches with none going: the
        # guard keeps its integer division defined, and nothing is taken.)
        spread = jnp.maximum(active, 1)
        rank, offset = slots % spread, slots // spread
        problem = order[rank]
        chunk = rounds[problem] + offset
        sampled = jax.vmap(lambda k, c: distinct_triples(jax.random.fold_in(k, c), n, samples))
        idx = sampled(keys[problem], chunk)
        cost, count, R, t = jax.vmap(round_best)(idx, *(x[problem] for x in data))
        count = count.astype(jnp.int32)

        # Replay each problem's rounds in order: slots sorted by (problem rank, round).
        sort = jnp.argsort(rank * size + offset)
        p_s, chunk_s = problem[sort], chunk[sort]
        first = jnp.concatenate([jnp.ones(1, bool), rank[sort][1:] != rank[sort][:-1]])
        inclusive = _segmented_scan(_lower, first, (cost[sort], count[sort], sort))
        # The best before each round: the running best of the earlier rounds, or the
        # problem's best so far, whichever is lower.
        shifted = tuple(jnp.concatenate([x[:1], x[:-1]]) for x in inclusive)
        prior = (best_cost[p_s], best_count[p_s], jnp.full(size, -1))
        before = tuple(jnp.where(first, p, s) for p, s in zip(prior, shifted, strict=True))
        before = _lower(prior, before)
        goes_on = wants(chunk_s, before[1])
        taken = _segmented_scan(lambda a, b: (a[0] & b[0],), first, (goes_on,))[0]
        taken = taken & (active > 0)

        # Per problem: rounds taken, and the best of them against its best so far.
        rounds = rounds + jnp.zeros(size, rounds.dtype).at[p_s].add(taken.astype(rounds.dtype))
        masked = jnp.where(taken, cost[sort], jnp.inf)
        new_cost = jnp.full(size, jnp.inf, best_cost.dtype).at[p_s].min(masked)
        winner = (
            jnp.full(size, size, jnp.int32)
            .at[p_s]
            .min(jnp.where(taken & (masked == new_cost[p_s]), sort, size).astype(jnp.int32))
        )
        better = new_cost < best_cost
        pick = jnp.where(better, winner, 0)
        best_cost = jnp.where(better, new_cost, best_cost)
        best_count = jnp.where(better, count[pick], best_count)
        best_R = jnp.where(better[:, None, None], R[pick], best_R)
        best_t = jnp.where(better[:, None], t[pick], best_t)
        going = going & wants(rounds, best_count)
        return going, rounds, best_cost, best_count, best_R, best_t

    dtype = data[0].dtype
    rounds = jnp.zeros(size, jnp.int32)
    count = jnp.zeros(size, jnp.int32)
    start = (
        wants(rounds, count),
        rounds,
        jnp.full(size, jnp.inf, dtype),
        count,
        jnp.broadcast_to(jnp.eye(3, dtype=dtype), (size, 3, 3)),
        jnp.zeros((size, 3), dtype),
    )
    _, rounds, _, _, R, t = jax.lax.while_loop(cond, body, start)
    return R, t, rounds * samples
