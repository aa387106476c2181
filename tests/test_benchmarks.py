"""The benchmark scripts still run: each one's ``--quick`` mode in a subprocess.

Benchmarks are not tests: nothing here asserts a timing. A script that takes ``--json``
must write a JSON file with its results; the accuracy script must also write its plots.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
SCRIPTS = sorted(p for p in BENCH.glob("*.py") if not p.name.startswith("_"))


def _run(script: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(script), "--quick", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )


def _check(proc: subprocess.CompletedProcess) -> None:
    assert proc.returncode == 0, (
        f"exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    )


def _check_bench_ops(data: dict, stdout: str, tmp_path: Path) -> None:
    """Every job is timed for so3jax and the copy bound, with jaxlie and scipy where they exist."""
    assert len({r["job"] for r in data["ops"]}) >= 15
    for row in data["ops"]:
        assert row["so3jax_s"] > 0 and row["copy_s"] > 0, row["job"]
    assert data["chains"] and data["grad"]
    assert "jaxlie / so3jax" in stdout and "so3jax / copy" in stdout


def _check_accuracy(data: dict, stdout: str, tmp_path: Path) -> None:
    for dtype in ("float32", "float64"):
        assert set(data["angles"][dtype]["so3jax"]) == {"exp", "log", "roundtrip", "distance"}
    assert (tmp_path / "figures" / "accuracy.png").stat().st_size > 10_000
    assert (tmp_path / "figures" / "accuracy_derivative_euler.png").stat().st_size > 10_000
    assert "max error, all angles" in stdout


EXTRA_CHECKS = {"bench_ops": _check_bench_ops, "accuracy": _check_accuracy}


@pytest.mark.parametrize("script", SCRIPTS, ids=[p.stem for p in SCRIPTS])
def test_quick_mode_runs(script, tmp_path):
    source = script.read_text()
    if "--quick" not in source:
        pytest.skip(f"{script.name} has no --quick mode")
    if "jaxlie" in source:
        pytest.importorskip("jaxlie")
    args = []
    writes_json = '"--json"' in source
    if writes_json:
        args += ["--json", str(tmp_path / "out.json")]
    if '"--figures"' in source:
        args += ["--figures", str(tmp_path / "figures")]
    proc = _run(script, *args)
    _check(proc)
    if writes_json:
        data = json.loads((tmp_path / "out.json").read_text())
        assert data, "empty JSON"
        if script.stem in EXTRA_CHECKS:
            EXTRA_CHECKS[script.stem](data, proc.stdout, tmp_path)
