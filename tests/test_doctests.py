"""Run the docstring examples of every so3jax module as doctests.

The examples assume ``import jax``, ``import jax.numpy as jnp``, ``import numpy as np``
and ``import so3jax as so3`` (the globals given here). They run as a reader runs them,
with x64 off (float32 results), and under the suite's strict dtype promotion and
rank promotion "raise". Printed numbers are compared to 2e-4 (the examples print 4
decimals), so float32 and float64 results, and a printed -0. against 0., are both
accepted; the text around the numbers must match up to whitespace.
"""

from __future__ import annotations

import doctest
import importlib
import inspect
import pkgutil
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import so3jax

DOCS = Path(__file__).resolve().parent.parent / "docs"
PAGES = sorted(p.name for p in DOCS.glob("*.md")) if DOCS.is_dir() else []

MODULES = sorted(
    ["so3jax"] + [m.name for m in pkgutil.walk_packages(so3jax.__path__, "so3jax.") if not m.ispkg]
)

# One number as numpy and Python print it (also nan/inf).
_NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?|[-+]?nan|[-+]?inf")


class NumericChecker(doctest.OutputChecker):
    """Compare printed numbers to a tolerance, the text between them up to whitespace."""

    atol = 2e-4
    rtol = 1e-4

    def check_output(self, want: str, got: str, optionflags: int) -> bool:
        if super().check_output(want, got, optionflags):
            return True
        want_nums, got_nums = _NUMBER.findall(want), _NUMBER.findall(got)
        if len(want_nums) != len(got_nums):
            return False

        def text(s: str) -> str:
            return re.sub(r"\s+", "", _NUMBER.sub("#", s))

        if text(want) != text(got):
            return False
        expected = np.array([float(x) for x in want_nums])
        received = np.array([float(x) for x in got_nums])
        return bool(np.allclose(received, expected, rtol=self.rtol, atol=self.atol, equal_nan=True))


def _globs() -> dict:
    from so3jax import averaging, fitting

    return {
        "jax": jax, "jnp": jnp, "np": np, "so3": so3jax, "fitting": fitting, "averaging": averaging,
    }  # fmt: skip


def _run(module_name: str) -> tuple[int, int, str]:
    module = importlib.import_module(module_name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    flags = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE
    runner = doctest.DocTestRunner(checker=NumericChecker(), optionflags=flags)
    report: list[str] = []
    for test in finder.find(module, module_name, globs=_globs()):
        runner.run(test, out=report.append)
    result = runner.summarize(verbose=False)
    return result.failed, result.attempted, "".join(report)


@pytest.mark.parametrize("module_name", MODULES)
def test_doctests(module_name):
    with jax.enable_x64(False):
        failed, _, report = _run(module_name)
    assert failed == 0, report


@pytest.mark.parametrize("page", PAGES)
def test_doc_pages(page):
    """The ``>>>`` examples of the documentation pages (docs/*.md), run the same way."""
    # Code fences end an example's expected output.
    text = re.sub(r"^\s*```.*$", "", (DOCS / page).read_text(), flags=re.M)
    test = doctest.DocTestParser().get_doctest(text, _globs(), page, str(DOCS / page), 0)
    flags = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE
    runner = doctest.DocTestRunner(checker=NumericChecker(), optionflags=flags)
    report: list[str] = []
    with jax.enable_x64(False):
        runner.run(test, out=report.append)
    assert runner.summarize(verbose=False).failed == 0, "".join(report)


def _public_functions() -> dict[str, object]:
    """Every public function: so3jax.NAME, so3jax.quat.NAME, so3jax.euler.NAME,
    so3jax.mrp.NAME and those of the solver subpackages."""
    from so3jax import averaging, fitting

    out = {}
    for prefix, namespace in [
        ("so3", so3jax),
        ("so3.quat", so3jax.quat),
        ("so3.euler", so3jax.euler),
        ("so3.mrp", so3jax.mrp),
        ("fitting", fitting),
        ("averaging", averaging),
    ]:
        for name, obj in vars(namespace).items():
            if not name.startswith("_") and inspect.isfunction(obj):
                out[f"{prefix}.{name}"] = obj
    return out


def test_every_public_function_has_an_example():
    # In an "Examples:" section, which the API reference (griffe) renders as code.
    missing = [
        name
        for name, fn in _public_functions().items()
        if not re.search(r"^\s*Examples:\n(\s*\n)*\s*>>>", fn.__doc__ or "", re.M)
    ]
    assert not missing, f"public functions without an Examples: section: {missing}"


def test_the_checker_can_fail():
    checker = NumericChecker()
    assert checker.check_output("[0. 1. 0.]\n", "[-0.  1.00001  0.]\n", 0)
    assert not checker.check_output("[0. 1. 0.]\n", "[0. 1.01 0.]\n", 0)
    assert not checker.check_output("[0. 1. 0.]\n", "(0. 1. 0.)\n", 0)
    assert not checker.check_output("[0. 1.]\n", "[0. 1. 0.]\n", 0)
