"""Pose fitting on SO(3) x R^3 inside optimistix (needs the ``solvers`` extra).

``fit_rigid`` (3D-3D) and ``fit_camera_pose`` (PnP) solve batches of problems with
``LieLevenbergMarquardt``, a Levenberg-Marquardt solver for optimistix whose unknown is
the pose itself; the same solver takes any residual on rotations through
``optimistix.least_squares``. Without a start or with outliers: ``solve_pnp`` (the
closed-form PnP that is ``fit_camera_pose``'s default start), ``p3p`` (the minimal
solver) and the batched RANSAC estimators ``ransac_camera_pose`` and ``ransac_rigid``.
"""

from .._solvers._extra import require_solvers

require_solvers("so3jax.fitting")
del require_solvers

from .._solvers.results import RESULTS as RESULTS  # noqa: E402
from .._solvers.robust import LOSSES as LOSSES  # noqa: E402
from .._solvers.robust import RobustLoss as RobustLoss  # noqa: E402
from ._chart import normal_equations as normal_equations  # noqa: E402
from ._chart import retract as retract  # noqa: E402
from ._chart import tangent_size as tangent_size  # noqa: E402
from ._data import PnPProblems as PnPProblems  # noqa: E402
from ._data import RigidProblems as RigidProblems  # noqa: E402
from ._data import bal_pose_problems as bal_pose_problems  # noqa: E402
from ._data import load_bal as load_bal  # noqa: E402
from ._data import rotate_about_axis as rotate_about_axis  # noqa: E402
from ._data import start_about_centroid as start_about_centroid  # noqa: E402
from ._data import synthetic_planar_pnp_problems as synthetic_planar_pnp_problems  # noqa: E402
from ._data import synthetic_pnp_problems as synthetic_pnp_problems  # noqa: E402
from ._data import synthetic_rigid_problems as synthetic_rigid_problems  # noqa: E402
from ._fit import fit_camera_pose as fit_camera_pose  # noqa: E402
from ._fit import fit_rigid as fit_rigid  # noqa: E402
from ._lie import AbstractLieGaussNewton as AbstractLieGaussNewton  # noqa: E402
from ._lie import LieGaussNewton as LieGaussNewton  # noqa: E402
from ._lie import LieLevenbergMarquardt as LieLevenbergMarquardt  # noqa: E402
from ._options import FitOptions as FitOptions  # noqa: E402
from ._p3p import p3p as p3p  # noqa: E402
from ._pnp import solve_pnp as solve_pnp  # noqa: E402
from ._ransac import RansacFit as RansacFit  # noqa: E402
from ._ransac import ransac_camera_pose as ransac_camera_pose  # noqa: E402
from ._ransac import ransac_rigid as ransac_rigid  # noqa: E402
from ._residuals import Reprojection as Reprojection  # noqa: E402
from ._residuals import bal_in_front as bal_in_front  # noqa: E402
from ._residuals import bal_project as bal_project  # noqa: E402
from ._residuals import pinhole as pinhole  # noqa: E402
from ._residuals import pinhole_in_front as pinhole_in_front  # noqa: E402
from ._residuals import rigid_jacobian as rigid_jacobian  # noqa: E402
from ._residuals import rigid_normal_equations as rigid_normal_equations  # noqa: E402
from ._residuals import rigid_residuals as rigid_residuals  # noqa: E402
from ._status import PoseFit as PoseFit  # noqa: E402
