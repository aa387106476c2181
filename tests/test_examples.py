"""The example scripts run (``--quick``, in a subprocess) and write their figures."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.mark.parametrize("name", ["pose_fitting", "rotation_averaging"])
def test_example_runs_and_writes_its_figure(name, tmp_path):
    figure = tmp_path / f"{name}.png"
    # Full optimisation here (the rest of the suite compiles at level 0, conftest.py).
    env = {k: v for k, v in os.environ.items() if k != "JAX_DISABLE_MOST_OPTIMIZATIONS"}
    out = subprocess.run(
        [sys.executable, str(EXAMPLES / f"{name}.py"), "--quick", "--figure", str(figure)],
        capture_output=True, text=True, timeout=600, check=False, env=env,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert figure.stat().st_size > 10_000
    assert "wrote" in out.stdout
