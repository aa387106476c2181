"""Test configuration: x64 on, rank promotion raises, strict dtype promotion.

The library must keep float32 inputs in float32 with x64 on, and must broadcast
explicitly (rank promotion "raise"). Strict promotion catches a float64 constant
leaking into a float32 computation.

The suite compiles at XLA's default optimisation level. At level 0
(``JAX_DISABLE_MOST_OPTIMIZATIONS``) it is a quarter faster, but with jaxlib 0.10.2
test workers then died, in about half of the full runs, of a segmentation fault inside
XLA's compile call, in a different test each time.
"""

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")

# Tolerances per dtype: (value tolerance in radians / matrix entries, gradient tolerance).
TOL = {
    np.dtype(np.float32): 1e-6,
    np.dtype(np.float64): 1e-13,
}


@pytest.fixture(params=[np.float32, np.float64], ids=["float32", "float64"])
def dtype(request):
    return np.dtype(request.param)


@pytest.fixture
def tol(dtype):
    return TOL[dtype]


@pytest.fixture
def standard_promotion():
    """For tests that drive third-party JAX code written for standard promotion."""
    with jax.numpy_dtype_promotion("standard"):
        yield
