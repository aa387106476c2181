r"""Robust losses rho(s) of a squared residual norm s, shared by both solvers.

Every loss is written with u = s / c^2 for a scale c (in the residual's units) and
behaves like least squares near 0: rho(s) = s + O(s^2), rho'(0) = 1. Each is given in
three forms, all smooth at s = 0 (values, first and second derivatives finite; the one
removable singularity, Cauchy's log1p(u) / u, uses the double-``where`` Taylor branch):

- ``rho(s)``: the loss; a solver minimises sum_k rho(s_k);
- ``rho_over_s(s)``: rho(s) / s, so that sqrt(rho(s) / s) r is a reweighted residual
  whose squared norm is rho(s);
- ``weight(s)``: rho'(s), the weight of iteratively reweighted least squares (IRLS):
  d/dr rho(|r|^2) = 2 rho'(s) r, so a Gauss-Newton step on sum rho'(s_k) |r_k|^2 with
  the weights frozen has the exact gradient of the robust cost.

| kind | rho(s) | rho'(s) | large residuals |
|---|---|---|---|
| ``None`` | s | 1 | least squares |
| ``"huber"`` | s if u <= 1, else c^2 (2 sqrt(u) - 1) | min(1, 1 / sqrt(u)) | L1 |
| ``"cauchy"`` | c^2 log(1 + u) | 1 / (1 + u) | log |
| ``"geman_mcclure"`` | s / (1 + u) | 1 / (1 + u)^2 | bounded by c^2 |
| ``"l1"`` | 2 c^2 (sqrt(1 + u) - 1) | (1 + u)^(-1/2) | 2 c abs(r): L1 |
| ``"l_half"`` | 4 c^2 ((1 + u)^(1/4) - 1) | (1 + u)^(-3/4) | 4 c^(3/2) abs(r)^(1/2) |

Huber and Cauchy are scipy's ``least_squares(loss=..., f_scale=c)`` up to its factor
1/2. ``"l1"`` is the pseudo-Huber (Charbonnier) loss and ``"l_half"`` a smoothed
abs(r)^(1/2), members of Barron's general family: for abs(r) >> c they are the L1 and
L1/2 losses of robust rotation averaging, and a small c makes them so everywhere.

References:
    Barron, "A general and adaptive robust loss function", CVPR 2019.
    Chatterjee and Govindu, "Robust relative rotation averaging", TPAMI 2017 (L1, L1/2).
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

LossKind = Literal["huber", "cauchy", "geman_mcclure", "l1", "l_half"] | None
LOSSES: tuple[LossKind, ...] = (None, "huber", "cauchy", "geman_mcclure", "l1", "l_half")


def check_loss(fn: str, kind: object) -> None:
    """Raise ``ValueError`` naming ``fn`` unless ``kind`` is a known loss."""
    if kind not in LOSSES:
        names = ", ".join(repr(k) for k in LOSSES)
        raise ValueError(f"{fn}: unknown loss {kind!r}; expected one of {names}")


def _quarter_root_terms(u: Array) -> Array:
    # a^3 + a^2 + a + 1 with a = (1 + u)^(1/4): (a - 1) times it is a^4 - 1 = u.
    a = jnp.sqrt(jnp.sqrt(1 + u))
    return ((a + 1) * a + 1) * a + 1


def _log1p_over_x(u: Array) -> Array:
    # Taylor branch below eps^(1/4): the next term, u^5 / 6, is below rounding there.
    cutoff = float(jnp.finfo(u.dtype).eps) ** 0.25
    small = u < cutoff
    u_safe = jnp.where(small, 1.0, u)
    taylor = 1.0 - u * (1 / 2 - u * (1 / 3 - u * (1 / 4 - u / 5)))
    return jnp.where(small, taylor, jnp.log1p(u_safe) / u_safe)


class RobustLoss(eqx.Module):
    """A robust loss rho of squared residual norms, with its scale.

    Attributes:
        kind: ``None`` (least squares), ``"huber"``, ``"cauchy"``, ``"geman_mcclure"``,
            ``"l1"`` or ``"l_half"`` (see the module docstring for the formulas).
        scale: c, in the units of the residual (pixels, metres, radians); residual
            norms well below c are treated as least squares. A Python float or a
            scalar array (traced under ``jit``).
    """

    kind: LossKind = eqx.field(static=True, default=None)
    scale: float | Array = 1.0

    def __check_init__(self):
        check_loss("RobustLoss", self.kind)

    def _u(self, s: Array) -> Array:
        c = jnp.asarray(self.scale, s.dtype)
        return s / (c * c)

    def rho(self, s: ArrayLike) -> Array:
        """The loss rho(s) of squared norms s >= 0, same shape."""
        s = jnp.asarray(s)
        if self.kind is None:
            return s
        return s * self.rho_over_s(s)

    def rho_over_s(self, s: ArrayLike) -> Array:
        """rho(s) / s, in (0, 1], equal to 1 at s = 0."""
        s = jnp.asarray(s)
        if self.kind is None:
            return jnp.ones_like(s)
        u = self._u(s)
        if self.kind == "huber":
            inlier = u <= 1
            u_safe = jnp.where(inlier, 1.0, u)
            return jnp.where(inlier, 1.0, 2 / jnp.sqrt(u_safe) - 1 / u_safe)
        if self.kind == "cauchy":
            return _log1p_over_x(u)
        if self.kind == "geman_mcclure":
            return 1 / (1 + u)
        if self.kind == "l1":
            return 2 / (jnp.sqrt(1 + u) + 1)
        return 4 / _quarter_root_terms(u)  # l_half

    def weight(self, s: ArrayLike) -> Array:
        """The IRLS weight rho'(s), in (0, 1], equal to 1 at s = 0."""
        s = jnp.asarray(s)
        if self.kind is None:
            return jnp.ones_like(s)
        u = self._u(s)
        if self.kind == "huber":
            inlier = u <= 1
            return jnp.where(inlier, 1.0, 1 / jnp.sqrt(jnp.where(inlier, 1.0, u)))
        if self.kind == "cauchy":
            return 1 / (1 + u)
        if self.kind == "geman_mcclure":
            return 1 / (1 + u) ** 2
        if self.kind == "l1":
            return 1 / jnp.sqrt(1 + u)
        root = jnp.sqrt(1 + u)
        return 1 / (root * jnp.sqrt(root))  # l_half
