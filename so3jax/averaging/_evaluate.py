"""Accuracy of an estimate against ground truth, up to the global rotation (the gauge)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

import so3jax as so3


class Evaluation(NamedTuple):
    """Angular errors in degrees (NumPy floats and arrays) and the alignment used."""

    mean_deg: float
    median_deg: float
    max_deg: float
    errors_deg: np.ndarray
    alignment: np.ndarray


@jax.jit
def _aligned_errors(R_est, R_gt):
    G = so3.geodesic_median(R_gt @ jnp.swapaxes(R_est, -1, -2))
    return G, so3.distance(G @ R_est, R_gt)


def evaluate(R_est: ArrayLike, R_gt: ArrayLike) -> Evaluation:
    """Angular error to ground truth after one global alignment, in degrees.

    Alignment: G = ``so3jax.geodesic_median`` (L1, Weiszfeld) of the per-node offsets
    R_gt_i R_est_i^T, robust to a minority of badly wrong nodes (a least-squares
    alignment can double the median error); then error_i = angle(G R_est_i, R_gt_i).

    Args:
        R_est, R_gt: (n, 3, 3) body-to-world rotations.

    Returns:
        An ``Evaluation``: mean, median and max error, the errors (n,), and G (3, 3).

    Examples:
        >>> R = so3.random(jax.random.key(0), (5,))
        >>> print(averaging.evaluate(so3.rz(0.3) @ R, R).max_deg < 1e-3)
        True
    """
    R_est = jnp.asarray(R_est)
    G, err = _aligned_errors(R_est, jnp.asarray(R_gt).astype(R_est.dtype))
    err = np.rad2deg(np.asarray(err, np.float64))
    return Evaluation(
        float(np.mean(err)), float(np.median(err)), float(np.max(err)), err, np.asarray(G)
    )
