"""The preference C_β shared by the AIF and MPPI controllers: scene, geometry, clearances, reward.

:mod:`~controllers.preference.scene` builds one decision's arrays from the observation (goal, the others
and their predicted poses); :mod:`~controllers.preference.geometry` the drivable area's edges and a road's
walls and frame; :mod:`~controllers.preference.clearance` the gaps of predicted states to the others and to
the boundary; :mod:`~controllers.preference.objective` the reward R and the surprise −log C_β.
"""

from controllers.preference.clearance import boundary_clearance, vehicle_clearance
from controllers.preference.config import PreferenceConfig
from controllers.preference.geometry import boundary_edges, road_frame, road_walls
from controllers.preference.heading import Heading
from controllers.preference.objective import HOLD_TOL, in_spot, reward, surprise
from controllers.preference.scene import Scene, followers

__all__ = [
    "HOLD_TOL",
    "Heading",
    "PreferenceConfig",
    "Scene",
    "boundary_clearance",
    "boundary_edges",
    "followers",
    "in_spot",
    "reward",
    "road_frame",
    "road_walls",
    "surprise",
    "vehicle_clearance",
]
