"""The boundary checks of ``average_rotations``, at trace time.

Every message names the function, the argument, the expected and the received shape or
value. Indices are checked where they are concrete; traced ones are marked for the
solve, which leaves their edges out.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from .._solvers.checks import check_trailing


def prepare_inputs(
    edges: ArrayLike,
    R_rel: ArrayLike,
    num_nodes: int,
    weights: ArrayLike | None,
    R_init: ArrayLike | None,
) -> tuple[Array, Array, Array, Array | None, np.ndarray | None]:
    """Check and cast the arguments of ``average_rotations``.

    Returns:
        (edges int32 with traced out-of-range indices set to -1, R_rel in the compute
        dtype, weights, R_init or None, the edges as given in NumPy or None if traced).
    """
    name = "average_rotations"
    if isinstance(num_nodes, bool) or not isinstance(num_nodes, (int, np.integer)):
        raise ValueError(f"{name}: expected num_nodes a Python int, got {num_nodes!r}")
    if num_nodes < 1:
        raise ValueError(f"{name}: expected num_nodes >= 1, got {num_nodes}")
    R_rel = jnp.asarray(R_rel)
    check_trailing(name, "R_rel", R_rel, (3, 3))
    if R_rel.ndim != 3:
        raise ValueError(f"{name}: expected R_rel of shape (m, 3, 3), got shape {R_rel.shape}")
    if jnp.issubdtype(R_rel.dtype, jnp.complexfloating):
        raise ValueError(f"{name}: expected real R_rel, got {R_rel.dtype}")
    if not jnp.issubdtype(R_rel.dtype, jnp.floating) or R_rel.dtype.itemsize < 4:
        R_rel = R_rel.astype(jnp.float32 if R_rel.dtype.itemsize < 4 else float)
    dtype, m = R_rel.dtype, R_rel.shape[0]
    try:  # the indices as given, where they are known (not under a user's jit)
        concrete = np.asarray(edges)
    except jax.errors.TracerArrayConversionError:
        concrete = None
    edges = jnp.asarray(edges)
    kind = edges.dtype if concrete is None else concrete.dtype
    if edges.shape != (m, 2) or not jnp.issubdtype(kind, jnp.integer):
        raise ValueError(
            f"{name}: expected integer edges of shape ({m}, 2), got {kind} {edges.shape}"
        )
    if concrete is not None:  # checked before the cast to int32 can wrap them
        bad = np.argwhere((concrete < 0) | (concrete >= num_nodes))
        if bad.size:
            k, c = (int(x) for x in bad[0])
            raise ValueError(
                f"{name}: edges must hold node indices in [0, num_nodes) = [0, {num_nodes}), "
                f"got edges[{k}, {c}] = {int(concrete[k, c])} ({len(bad)} out of range)"
            )
    # One index dtype inside, with or without x64; a traced index out of range becomes
    # -1 first (the cast could wrap it into range), and such edges are left out.
    wide = edges if edges.dtype.itemsize >= 4 else edges.astype(jnp.int32)
    outside = (wide < 0) | (wide >= num_nodes)
    edges = jnp.where(outside, jnp.int32(-1), edges.astype(jnp.int32))
    if weights is None:
        weights = jnp.ones(m, dtype)
    weights = jnp.asarray(weights)
    if weights.shape != (m,):
        raise ValueError(f"{name}: expected weights of shape ({m},), got shape {weights.shape}")
    weights = weights.astype(dtype)
    if R_init is not None:
        R_init = jnp.asarray(R_init)
        if R_init.shape != (num_nodes, 3, 3):
            raise ValueError(
                f"{name}: expected R_init of shape ({num_nodes}, 3, 3), got shape {R_init.shape}"
            )
        R_init = R_init.astype(dtype)
    return edges, R_rel, weights, R_init, concrete
