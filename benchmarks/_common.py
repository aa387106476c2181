"""Timing, copy-bound and reporting code shared by the benchmark scripts.

Timing: every jitted contender is lowered and compiled once (compile time measured
apart), called once to warm up, then timed round-robin with the other contenders (one
sample each per round) so that a noisy, shared machine hits them alike. A sample is
``number`` back-to-back calls, each followed by ``block_until_ready``, with ``number``
chosen so that a sample lasts at least ``min_sample_s``; the reported time is the
median over rounds of sample time / ``number``.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import statistics
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def block(x):
    """Wait for every array in a pytree (numpy output passes through)."""
    return jax.block_until_ready(x)


@dataclass
class Contender:
    """One implementation of a job: ``fn(*args)``; ``jit`` says whether to compile it."""

    name: str
    fn: Callable
    args: tuple
    jit: bool = True
    library: str = ""
    note: str = ""


@dataclass
class Timing:
    median_s: float
    compile_s: float = float("nan")
    samples: list[float] = field(default_factory=list)
    number: int = 1


def compile_fn(fn: Callable, *args) -> tuple[Callable, float]:
    """``jax.jit(fn)`` lowered and compiled for ``args``; returns (executable, seconds)."""
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - start


def _sample(fn: Callable, args: tuple, number: int) -> float:
    start = time.perf_counter()
    for _ in range(number):
        block(fn(*args))
    return (time.perf_counter() - start) / number


def race(
    contenders: Sequence[Contender], repeats: int, min_sample_s: float = 2e-3
) -> dict[str, Timing]:
    """Median seconds per call of each contender (round-robin), with compile times."""
    ready: dict[str, tuple[Callable, tuple, int]] = {}
    compile_s: dict[str, float] = {}
    for c in contenders:
        fn = c.fn
        if c.jit:
            fn, compile_s[c.name] = compile_fn(c.fn, *c.args)
        first = _sample(fn, c.args, 1)  # warm-up
        first = min(first, _sample(fn, c.args, 1))
        number = max(1, min(10_000, int(min_sample_s / max(first, 1e-7))))
        ready[c.name] = (fn, c.args, number)
    samples: dict[str, list[float]] = {name: [] for name in ready}
    for _ in range(repeats):
        for name, (fn, args, number) in ready.items():
            samples[name].append(_sample(fn, args, number))
    return {
        name: Timing(statistics.median(ts), compile_s.get(name, float("nan")), ts, ready[name][2])
        for name, ts in samples.items()
    }


# ---------------------------------------------------------------------------
# The copy bound
# ---------------------------------------------------------------------------


def copy_bound_fn(out_shape: Sequence[int]) -> Callable:
    """A kernel that reads every input byte once and writes an output of ``out_shape``.

    Each input, flattened per batch element to k columns, is cut into blocks of the
    output's m columns (the last block, or an input narrower than m, zero-padded) and
    the blocks are summed: one add per input element, the least work any kernel with
    these inputs and this output must do. Slices, pads and adds of (n, m) arrays fuse
    into one vectorised loop.
    """
    out_shape = tuple(out_shape)
    m = int(np.prod(out_shape[1:])) if len(out_shape) > 1 else 1

    def bound(*xs):
        n = xs[0].shape[0]
        acc = None
        for x in xs:
            x = x.reshape(n, -1)
            k = x.shape[1]
            for start in range(0, k, m):
                block = x[:, start : start + m]
                if block.shape[1] < m:
                    block = jnp.pad(block, ((0, 0), (0, m - block.shape[1])))
                acc = block if acc is None else acc + block
        return acc.reshape(out_shape)

    return bound


def nbytes(tree) -> int:
    return int(sum(np.asarray(x).nbytes for x in jax.tree_util.tree_leaves(tree)))


# ---------------------------------------------------------------------------
# Machine, versions, output
# ---------------------------------------------------------------------------


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _version(module: str) -> str:
    try:
        return importlib.metadata.version(module)
    except importlib.metadata.PackageNotFoundError:  # an optional peer that is absent
        return "absent"


def machine_info() -> dict:
    """CPU, core count, load, and the versions of everything timed."""
    try:
        load = os.getloadavg()
    except OSError:
        load = (float("nan"),) * 3
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).parent,
            check=False,
        ).stdout.strip()
    except OSError:
        commit = ""
    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "load_average_1_5_15": [round(x, 2) for x in load],
        "device": str(jax.devices()[0].device_kind),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": _version("jaxlib"),
        "numpy": np.__version__,
        "scipy": _version("scipy"),
        "jaxlie": _version("jaxlie"),
        "so3jax": _version("so3jax"),
        "so3jax_commit": commit,
        "x64": bool(jax.config.jax_enable_x64),
        "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }


def machine_line(info: dict) -> str:
    return (
        f"{info['cpu']}, {info['cores']} cores (load {info['load_average_1_5_15'][0]}), "
        f"python {info['python']}, jax {info['jax']}, numpy {info['numpy']}, "
        f"scipy {info['scipy']}, jaxlie {info['jaxlie']}, so3jax {info['so3jax']} "
        f"({info['so3jax_commit']}), {info['date_utc']}"
    )


def write_json(path: str | Path, data: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1, default=_jsonable) + "\n")


def _jsonable(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def fmt_time(seconds: float) -> str:
    """Seconds as a short human string: 12.3 us, 4.56 ms, 1.23 s."""
    if seconds is None or not np.isfinite(seconds):
        return "-"
    if seconds < 1e-3:
        return f"{seconds * 1e6:.1f} us"
    if seconds < 1.0:
        return f"{seconds * 1e3:.2f} ms"
    return f"{seconds:.2f} s"


def fmt_ratio(x: float | None) -> str:
    if x is None or not np.isfinite(x):
        return "-"
    return f"{x:.2f}" if x < 10 else f"{x:.0f}" if x >= 100 else f"{x:.1f}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)
