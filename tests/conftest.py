"""Test configuration: x64 on, rank promotion raises, strict dtype promotion.

The library must keep float32 inputs in float32 with x64 on, and must broadcast
explicitly (rank promotion "raise"). Strict promotion catches a float64 constant
leaking into a float32 computation.

The suite is compile-bound, so XLA's backend runs at optimisation level 0
(``JAX_DISABLE_MOST_OPTIMIZATIONS``; set in the environment so the benchmark
subprocesses inherit it). The programs are the same at the HLO level, which is
where every numerical decision is made; only the machine code is less tuned. The
example scripts run at full optimisation, as a user runs them (test_examples.py).

Each compiled program keeps about three memory mappings of machine code alive for as
long as JAX caches it, and a test worker compiles tens of thousands of them. At the
kernel's limit (``vm.max_map_count``, 65,530 by default) the next mapping fails and
XLA's compiler dies of a segmentation fault, in whichever test compiles then (a worker's
core dump had 65,531 segments). So after a test that leaves the worker above
``MAX_MAPPINGS``, JAX's caches are cleared (the later tests compile what they need
again).
"""

import gc
import os
from pathlib import Path

os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

# Memory mappings of a worker above which its compiled programs are dropped: well below
# the kernel's default limit of 65,530, well above what one test file makes.
MAX_MAPPINGS = 30_000
_MAPS = Path("/proc/self/maps")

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


def _mappings() -> int:
    with _MAPS.open("rb") as maps:
        return sum(1 for _ in maps)


@pytest.fixture(autouse=True)
def _bounded_mappings():
    """Clear JAX's caches after a test that leaves too many memory mappings (Linux)."""
    yield
    if _MAPS.exists() and _mappings() > MAX_MAPPINGS:
        jax.clear_caches()
        gc.collect()
