"""The outcome of a solve: optimistix's ``RESULTS`` with the outcomes of rotation problems.

One item per problem (fitting) or per graph (averaging), usable under ``jit`` and
``vmap``: compare with ``sol.result == RESULTS.successful``, read the message with
``RESULTS[sol.result]`` (eagerly).
"""

from __future__ import annotations

import optimistix as optx


class RESULTS(optx.RESULTS):  # pyright: ignore[reportGeneralTypeIssues]
    """optimistix's outcomes plus those specific to rotation problems.

    Inherited: ``successful``, ``nonlinear_max_steps_reached`` (no convergence within
    the step limit), ``nonlinear_divergence``, ``nonfinite`` (a NaN or Inf in the data,
    the start or the iterates), and lineax's linear-solve outcomes (``singular``, ...).
    """

    underdetermined = (
        "The data do not determine the answer: too few points or edges, or points in a "
        "degenerate configuration (the normal equations are rank deficient)."
    )
    behind_camera = (
        "The fitted pose puts points of positive weight behind the camera: the "
        "reprojection error is explained by a mirrored scene (cheirality failure)."
    )
    invalid_start = (
        "The initial rotation is not a rotation matrix (R^T R != I or det != 1, to 1e-3): "
        "the solve started from the nearest rotation instead."
    )
    invalid_edge = (
        "An edge joins a node index outside [0, num_nodes), has a negative weight or a "
        "measurement far from any rotation: it was left out."
    )
    disconnected = (
        "The view graph is not connected: the relative rotations do not fix the "
        "rotations of one component with respect to another."
    )
    local_minimum = (
        "The solver converged, but to a pose whose cost is higher than that of another "
        "pose it knows (the closed-form estimate): a local minimum, not the answer."
    )
    residual_too_large = (
        "The solver converged, but the robust RMS residual exceeds the stated noise "
        "level times the allowed factor: the data are not explained by the pose."
    )
    poorly_determined = (
        "The solver converged, but the data determine the rotation only loosely: the "
        "allowed factor times its predicted RMS error (from the Gauss-Newton covariance) "
        "exceeds the stated rotation tolerance."
    )
