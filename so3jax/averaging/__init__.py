"""Multiple rotation averaging on view graphs (needs the ``solvers`` extra).

``average_rotations`` recovers absolute rotations from relative ones with a chordal
initialisation and robust reweighted Gauss-Newton; loaders read g2o and EDGE3 pose
graphs, ``synthetic_graph`` makes test graphs, ``evaluate`` measures an estimate.
"""

from .._solvers._extra import require_solvers

require_solvers("so3jax.averaging")
del require_solvers

from .._solvers.results import RESULTS as RESULTS  # noqa: E402
from .._solvers.robust import LOSSES as LOSSES  # noqa: E402
from .._solvers.robust import RobustLoss as RobustLoss  # noqa: E402
from ._evaluate import Evaluation as Evaluation  # noqa: E402
from ._evaluate import evaluate as evaluate  # noqa: E402
from ._files import PoseGraph as PoseGraph  # noqa: E402
from ._files import load_pose_graph as load_pose_graph  # noqa: E402
from ._files import ypr_to_matrix as ypr_to_matrix  # noqa: E402
from ._graph import chain_rotations as chain_rotations  # noqa: E402
from ._graph import component_labels as component_labels  # noqa: E402
from ._options import AveragingOptions as AveragingOptions  # noqa: E402
from ._options import RotationAveraging as RotationAveraging  # noqa: E402
from ._residuals import chordal_cost as chordal_cost  # noqa: E402
from ._residuals import edge_angles as edge_angles  # noqa: E402
from ._residuals import edge_residuals as edge_residuals  # noqa: E402
from ._solve import average_rotations as average_rotations  # noqa: E402
from ._synthetic import SyntheticGraph as SyntheticGraph  # noqa: E402
from ._synthetic import random_geometric_graph as random_geometric_graph  # noqa: E402
from ._synthetic import synthetic_graph as synthetic_graph  # noqa: E402
from ._synthetic import synthetic_view_graph as synthetic_view_graph  # noqa: E402
