"""Input checking, dtype policy and the safe-branch helper shared by every module.

Dtype policy (DESIGN.md): the output has the input's floating dtype; integers are
promoted to JAX's default float; float16/bfloat16 are computed in float32 and cast
back. Shapes are checked at trace time; values never raise.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike, DTypeLike


def default_float() -> np.dtype:
    """JAX's default floating dtype (float64 when ``jax_enable_x64`` is on)."""
    return jnp.zeros((), dtype=float).dtype


def float_dtype(x: ArrayLike) -> np.dtype:
    """The floating dtype an input maps to: its own, or the default float for ints/bools."""
    dtype = jnp.result_type(x)
    if jnp.issubdtype(dtype, jnp.floating):
        return dtype
    return default_float()


def compute_dtype(dtype: DTypeLike) -> np.dtype:
    """Dtype used internally: half precision is computed in float32."""
    return jnp.dtype(jnp.float32) if jnp.dtype(dtype).itemsize < 4 else jnp.dtype(dtype)


def _shape_str(trailing: Sequence[int]) -> str:
    inner = ", ".join(str(n) for n in trailing)
    return f"(..., {inner})" if trailing else "(...)"


def check_shape(fn: str, arg: str, x: Array, trailing: Sequence[int]) -> None:
    """Raise ``ValueError`` unless ``x.shape`` ends with ``trailing`` and ``x`` is real."""
    k = len(trailing)
    if x.ndim < k or tuple(x.shape[x.ndim - k :]) != tuple(trailing):
        raise ValueError(
            f"so3jax.{fn}: expected {arg} of shape {_shape_str(trailing)}, "
            f"got shape {tuple(x.shape)}"
        )
    if jnp.issubdtype(x.dtype, jnp.complexfloating):
        # jnp's astype would drop the imaginary part with only a warning.
        raise ValueError(f"so3jax.{fn}: expected {arg} to be real, got dtype {x.dtype}")


def prepare(fn: str, *args: tuple[str, ArrayLike, Sequence[int]]) -> tuple[list[Array], np.dtype]:
    """Check trailing shapes and cast every argument to one compute dtype.

    Each argument is given as ``(name, value, trailing_shape)``. Returns the cast
    arrays and the dtype the result should be cast back to (the promoted floating
    dtype of the inputs).
    """
    arrays = [jnp.asarray(value) for _, value, _ in args]
    for (name, _, trailing), x in zip(args, arrays, strict=True):
        check_shape(fn, name, x, trailing)
    if len(arrays) > 1:
        named = [(name, x, len(core)) for (name, _, core), x in zip(args, arrays, strict=True)]
        check_batch(fn, named)
    # Integer arguments take the floating dtype of the others; weakly typed Python
    # floats defer to arrays (result_type on the arrays keeps weak types).
    floats = [x for x in arrays if jnp.issubdtype(x.dtype, jnp.floating)]
    out_dtype = jnp.result_type(*floats) if floats else default_float()
    work = compute_dtype(out_dtype)
    return [x.astype(work) for x in arrays], out_dtype


def check_batch(fn: str, named: Sequence[tuple[str, Array, int]]) -> None:
    """Raise ``ValueError`` unless the batch axes (all but the last ``k``) broadcast."""
    batches = [tuple(x.shape[: x.ndim - k]) for _, x, k in named]
    try:
        np.broadcast_shapes(*batches)
    except ValueError:
        listed = ", ".join(f"{name} {b}" for (name, _, _), b in zip(named, batches, strict=True))
        raise ValueError(
            f"so3jax.{fn}: the batch axes of its arguments do not broadcast: {listed}"
        ) from None


def broadcast_batch(*pairs: tuple[Array, int]) -> list[Array]:
    """Broadcast the leading (batch) axes of arrays whose last ``k`` axes are core axes.

    Done explicitly so that the library also works with
    ``jax_numpy_rank_promotion="raise"``.
    """
    batch = jnp.broadcast_shapes(*(x.shape[: x.ndim - k] for x, k in pairs))
    return [jnp.broadcast_to(x, batch + x.shape[x.ndim - k :]) for x, k in pairs]


def eps(x: Array) -> float:
    """Machine epsilon of the array's dtype, as a Python float (weakly typed)."""
    return float(jnp.finfo(x.dtype).eps)


def taylor_where(
    x: Array,
    cutoff: float,
    taylor: Callable[[Array], Array],
    closed: Callable[[Array], Array],
) -> Array:
    """Evaluate a smooth function of ``x`` (usually theta^2) with a Taylor branch below ``cutoff``.

    The double-``where`` pattern: the closed form is evaluated on a safe input in the
    small region, so neither branch produces NaN/Inf and every derivative of the
    selected branch flows through. The Taylor polynomial takes the raw ``x`` so its
    derivatives are exact at 0.
    """
    small = x < cutoff
    x_safe = jnp.where(small, cutoff, x)
    return jnp.where(small, taylor(x), closed(x_safe))


def safe_sqrt(x: Array) -> Array:
    """sqrt clamped at 0 (rounding can make a sum of squares' difference negative) whose
    gradient at 0 is 0 instead of Inf. NaN in gives NaN out. The one guarded sqrt."""
    nonpositive = x <= 0  # False for NaN
    return jnp.where(nonpositive, 0.0, jnp.sqrt(jnp.where(nonpositive, 1.0, x)))


def safe_divide(num: Array, den: Array, at_zero: ArrayLike = 0.0) -> Array:
    """num / den, and ``at_zero`` where den == 0 (no data, a zero vector), with finite
    derivatives there (the double ``where``). NaN in gives NaN out: NaN is not 0. The
    one guarded division."""
    zero = den == 0
    return jnp.where(zero, at_zero, num / jnp.where(zero, 1.0, den))


def safe_norm(v: Array, axis: int = -1, keepdims: bool = False) -> Array:
    """Euclidean norm whose gradient at 0 is 0 instead of NaN (NaN stays NaN)."""
    return safe_sqrt(jnp.sum(v * v, axis=axis, keepdims=keepdims))


def default_atol(dtype: np.dtype) -> float:
    """Default tolerance of the boolean predicates: sqrt(eps) of the dtype."""
    return float(jnp.finfo(compute_dtype(dtype)).eps) ** 0.5
