"""Boundary checks of the solver entry points: shapes, counts and dtypes, at trace time.

Every message names the function, the argument, the expected and the received shape.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np
from jax import Array

import so3jax as so3

Trailing = Sequence[int | str]

# How far (max |R^T R - I|, |det R - 1|) a given rotation may be from SO(3) and still count
# as one written with rounding (float32 values cast to float64 are 1e-7 off): as the
# loaders' tolerance on quaternion norms.
ROTATION_ATOL = 1e-3


def as_rotation(R: Array) -> tuple[Array, Array]:
    """(whether R is a rotation to within ROTATION_ATOL, the nearest rotation to R), per
    matrix: the solvers work on the projection, so that their iterates stay rotations."""
    return so3.is_rotation(R, atol=ROTATION_ATOL), so3.project(R)


# Newton-Schulz steps of ``near_rotation``: its error e -> 3 e^2 / 4 per step goes from
# ROTATION_ATOL's 2e-3 to below float64 rounding in three.
_POLISH_STEPS = 3


def near_rotation(R: Array) -> tuple[Array, Array]:
    """``as_rotation`` for matrices that are used only where they pass: the same flag,
    and the nearest rotation by Newton-Schulz steps R <- R (3 I - R^T R) / 2 (the polar
    factor to rounding within ROTATION_ATOL; meaningless elsewhere). A few matrix
    products where ``so3jax.project``'s closed form would compile to a large kernel."""
    X = R
    for _ in range(_POLISH_STEPS):
        X = 1.5 * X - 0.5 * X @ (jnp.swapaxes(X, -1, -2) @ X)
    return so3.is_rotation(R, atol=ROTATION_ATOL), X


def _describe(trailing: Trailing) -> str:
    return "(..., " + ", ".join(str(k) for k in trailing) + ")"


def check_trailing(fn: str, arg: str, x: Array, trailing: Trailing) -> None:
    """Raise ``ValueError`` unless the last axes of ``x`` match ``trailing`` (names
    such as "n" match any size)."""
    k = len(trailing)
    got = tuple(x.shape[x.ndim - k :]) if x.ndim >= k else None
    if got is None or any(
        isinstance(w, int) and g != w for g, w in zip(got, trailing, strict=True)
    ):
        raise ValueError(
            f"{fn}: expected {arg} of shape {_describe(trailing)}, got shape {tuple(x.shape)}"
        )


def check_same_count(fn: str, *args: tuple[str, Array, int]) -> None:
    """Paired inputs must have the same number of samples on the given axis (not broadcast)."""
    (name0, x0, axis0), *rest = args
    for name, x, axis in rest:
        if x.shape[axis] != x0.shape[axis0]:
            raise ValueError(
                f"{fn}: {name0} and {name} must have the same number of points, got shapes "
                f"{tuple(x0.shape)} and {tuple(x.shape)}"
            )


def batch_shape(fn: str, arrays: Sequence[tuple[str, Array, int]]) -> tuple[int, ...]:
    """The broadcast leading (batch) shape of arrays with ``k`` core axes each."""
    shapes = [x.shape[: x.ndim - k] for _, x, k in arrays]
    try:
        return tuple(np.broadcast_shapes(*shapes))
    except ValueError:
        listed = ", ".join(f"{name} {tuple(x.shape)}" for name, x, _ in arrays)
        raise ValueError(f"{fn}: the batch axes do not broadcast: {listed}") from None


def work_dtype(fn: str, *arrays: Array) -> tuple[np.dtype, np.dtype]:
    """(output dtype, compute dtype): the promoted floating dtype of the inputs (JAX's
    default float for integers), computed in float32 if it is half precision."""
    for x in arrays:
        if jnp.issubdtype(x.dtype, jnp.complexfloating):
            raise ValueError(f"{fn}: expected real input, got {x.dtype}")
    floats = [x.dtype for x in arrays if jnp.issubdtype(x.dtype, jnp.floating)]
    out = jnp.result_type(*floats) if floats else jnp.zeros((), float).dtype
    work = jnp.dtype(jnp.float32) if jnp.dtype(out).itemsize < 4 else jnp.dtype(out)
    return jnp.dtype(out), work
