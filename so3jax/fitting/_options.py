"""The options of ``fit_rigid``, ``fit_camera_pose`` and the RANSAC estimators."""

from __future__ import annotations

from typing import Literal

import equinox as eqx

from .._solvers.robust import LossKind, check_loss


def _number_or_none(name: str):
    """A converter to a Python float: a NumPy scalar as a static field would be taken for
    an array (equinox warns), and would hash apart from the equal float."""

    def convert(x):
        if x is None:
            return None
        try:
            return float(x)
        except (TypeError, ValueError):
            raise ValueError(f"FitOptions: {name} must be a number or None, got {x!r}") from None

    return convert


class FitOptions(eqx.Module):
    """Options of ``fit_rigid`` and ``fit_camera_pose`` (immutable; hashable, so that a
    repeated call with equal options reuses the compiled solver).

    Attributes:
        loss: robust loss on each point's squared residual norm: ``None`` (least
            squares), ``"huber"``, ``"cauchy"``, ``"geman_mcclure"``, ``"l1"`` or
            ``"l_half"`` (``so3jax.fitting.RobustLoss``).
        loss_scale: the loss's scale c, in the residual's units (the points' units for
            ``fit_rigid``, pixels for ``fit_camera_pose``).
        solver: ``"levenberg_marquardt"`` (default; any start) or ``"gauss_newton"``
            (fewer operations per step, for starts near the answer).
        rtol, atol: stopping tolerances on the Gauss-Newton step (radians for the
            rotation, relative to abs(t) plus absolute for the translation); None:
            1e-10 in float64, 1e-5 in float32.
        max_steps: iterations per problem (each one evaluates the residual once).
        noise: the noise level sigma of the observations, per coordinate, in the
            residual's units (pixels for ``fit_camera_pose``), or None (unknown). Given,
            a converged fit succeeds only if its robust RMS residual (from the median
            of the squared residuals) is at most ``NOISE_FACTOR`` (3) times sigma,
            ``residual_too_large`` otherwise.
        max_rotation_error: a tolerance on the rotation in radians, or None. Given, a
            converged fit succeeds only if ``UNCERTAINTY_FACTOR`` (4) times its
            predicted RMS rotation error (``PoseFit.rotation_error``, at ``noise``
            where given, else at the 99% upper bound of the estimated noise) is
            within it and no rival pose is about as cheap, ``poorly_determined``
            otherwise: the way to never call a loosely determined pose a success.
    """

    loss: LossKind = eqx.field(static=True, default=None)
    loss_scale: float = 1.0
    solver: Literal["levenberg_marquardt", "gauss_newton"] = eqx.field(
        static=True, default="levenberg_marquardt"
    )
    rtol: float | None = None
    atol: float | None = None
    max_steps: int = eqx.field(static=True, default=100)
    noise: float | None = eqx.field(static=True, default=None, converter=_number_or_none("noise"))
    max_rotation_error: float | None = eqx.field(
        static=True, default=None, converter=_number_or_none("max_rotation_error")
    )

    def __check_init__(self):
        check_loss("FitOptions", self.loss)
        if self.noise is not None and not self.noise > 0:
            raise ValueError(f"FitOptions: noise must be positive or None, got {self.noise!r}")
        if self.max_rotation_error is not None and not self.max_rotation_error > 0:
            raise ValueError(
                "FitOptions: max_rotation_error must be positive or None, got "
                f"{self.max_rotation_error!r}"
            )
        if self.solver not in ("levenberg_marquardt", "gauss_newton"):
            raise ValueError(
                f"FitOptions: unknown solver {self.solver!r}; expected "
                "'levenberg_marquardt' or 'gauss_newton'"
            )
