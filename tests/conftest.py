"""Test configuration: x64 on, rank promotion raises, strict dtype promotion.

The library must keep float32 inputs in float32 with x64 on, and must broadcast
explicitly (rank promotion "raise"). Strict promotion catches a float64 constant
leaking into a float32 computation.

The suite is compile-bound, so XLA's backend runs at optimisation level 0
(``JAX_DISABLE_MOST_OPTIMIZATIONS``; set in the environment so the benchmark
subprocesses inherit it). The programs are the same at the HLO level, which is
where every numerical decision is made; only the machine code is less tuned. The
example scripts run at full optimisation, as a user runs them (test_examples.py).
"""

import os

os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

import jax  # noqa: E402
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
