"""The robust losses shared by the solvers, against closed forms in mpmath, and the
solver extra's import boundary."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import mpmath
import numpy as np
import pytest

from so3jax.fitting import LOSSES, RobustLoss

C = 0.5
S = [0.0, 1e-30, 1e-12, 1e-6, 1e-3, 0.1, 0.2499, 0.25, 0.2501, 1.0, 100.0, 1e8]


def _reference(kind, s):
    """rho(s) and rho'(s) at 50 digits, written from the formulas' definitions."""
    mpmath.mp.dps = 50
    s, c = mpmath.mpf(s), mpmath.mpf(C)
    u = s / c**2

    def rho(s):
        u = s / c**2
        if kind is None:
            return s
        if kind == "huber":
            return s if u <= 1 else c**2 * (2 * mpmath.sqrt(u) - 1)
        if kind == "cauchy":
            return c**2 * mpmath.log1p(u)
        if kind == "geman_mcclure":
            return s / (1 + u)
        if kind == "l1":
            return 2 * c**2 * (mpmath.sqrt(1 + u) - 1)
        return 4 * c**2 * ((1 + u) ** mpmath.mpf(0.25) - 1)

    value = rho(s)
    if kind == "huber" and u == 1:
        slope = mpmath.mpf(1)  # both one-sided derivatives are 1 at the kink
    else:
        slope = mpmath.diff(rho, s) if s > 0 else mpmath.diff(rho, s, direction=1)
    return float(value), float(slope)


@pytest.mark.parametrize("kind", LOSSES)
def test_values_ratio_and_weight_against_mpmath(kind, dtype):
    loss = RobustLoss(kind, C)
    s = jnp.asarray(S, dtype)
    ref = np.array([_reference(kind, x) for x in S])
    rho, ratio, weight = jax.jit(lambda s: (loss.rho(s), loss.rho_over_s(s), loss.weight(s)))(s)
    assert rho.dtype == ratio.dtype == weight.dtype == dtype
    rtol = 1e-14 if dtype == np.float64 else 1e-6
    np.testing.assert_allclose(np.asarray(rho, np.float64), ref[:, 0], rtol=rtol, atol=0)
    np.testing.assert_allclose(np.asarray(weight, np.float64), ref[:, 1], rtol=rtol, atol=0)
    s64 = np.asarray(S)
    expected_ratio = np.where(s64 > 0, ref[:, 0] / np.where(s64 > 0, s64, 1), 1.0)
    np.testing.assert_allclose(np.asarray(ratio, np.float64), expected_ratio, rtol=rtol, atol=0)


@pytest.mark.parametrize("kind", LOSSES)
@pytest.mark.parametrize("form", ["rho", "rho_over_s", "weight"])
def test_first_and_second_derivatives_finite_at_zero(kind, form, dtype):
    f = getattr(RobustLoss(kind, C), form)
    zero = jnp.zeros((), dtype)
    d1 = jax.grad(f)(zero)
    d2 = jax.grad(jax.grad(f))(zero)
    assert np.isfinite(float(d1)) and np.isfinite(float(d2))
    # At 0 every loss is least squares to first order: rho'(0) = 1.
    if form == "rho":
        assert float(d1) == pytest.approx(1.0, rel=1e-6)


@pytest.mark.parametrize("kind", ["cauchy", "geman_mcclure", "l1", "l_half"])
def test_derivative_of_ratio_at_zero_matches_the_closed_form(kind):
    """d/ds (rho(s)/s) at 0 is rho''(0) / 2, with rho''(0) c^2 = -1, -2, -1/2, -3/4."""
    second = {"cauchy": -1.0, "geman_mcclure": -2.0, "l1": -0.5, "l_half": -0.75}[kind]
    got = jax.grad(RobustLoss(kind, C).rho_over_s)(jnp.zeros(()))
    np.testing.assert_allclose(float(got), second / 2 / C**2, rtol=1e-10)


def test_scale_is_traceable():
    f = jax.jit(lambda c, s: RobustLoss("cauchy", c).weight(s))
    np.testing.assert_allclose(float(f(2.0, 4.0)), 0.5)


def test_unknown_loss_is_a_clear_error():
    with pytest.raises(ValueError, match="RobustLoss: unknown loss 'tukey'; expected one of"):
        RobustLoss("tukey")


@pytest.mark.parametrize("package", ["so3jax.fitting", "so3jax.averaging"])
def test_import_without_the_extra_names_it(package):
    code = textwrap.dedent(
        f"""
        import sys
        sys.modules["optimistix"] = None  # hides the package from the importer
        import so3jax
        try:
            import {package}
        except ImportError as err:
            print(err)
        else:
            raise SystemExit("imported without optimistix")
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert f"{package} needs optimistix" in out.stdout
    assert "pip install 'so3jax[solvers]'" in out.stdout


def test_core_import_does_not_import_the_solvers():
    solvers = "('optimistix', 'lineax', 'equinox')"
    code = f"import so3jax, sys; print(sorted(m for m in {solvers} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
