"""The place a controller reads from its observation: the goal spot's size and the aisle's width.

Every distance of the controllers' spot behaviour is derived from these and the AV's size
(:func:`controllers.aif.behaviour.Distances`), not fitted to the built-in lots.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cosim.core.bus import Observation


@dataclass(frozen=True)
class SpotPlace:
    """The goal spot's size and the aisle in front of it, from ``Observation.place``."""

    depth: float
    """Along the spot's axis: twice the distance from its centre (the goal) to its mouth [m]."""
    width: float
    """Across the axis: the mouth's length [m]."""
    aisle: float
    """Width of the aisle in front of the mouth [m]."""


BUILT_IN = SpotPlace(5.5, 3.0, 8.0)
"""An observation without a place (a made-up one in a unit test): the built-in lots' spot and aisle [m]."""


def spot_place(obs: Observation) -> SpotPlace:
    """The goal spot's depth and width and the aisle's width of ``obs``."""
    mouth = obs.place.mouth
    if len(mouth) != 2:
        return BUILT_IN
    (ax, ay), (bx, by) = mouth
    mx, my = (ax + bx) / 2, (ay + by) / 2
    # rounded to a nanometre: a rotated polygon's last-bit rounding must not move the derived distances
    return SpotPlace(round(2 * math.hypot(obs.goal[0] - mx, obs.goal[1] - my), 9),
                     round(math.hypot(bx - ax, by - ay), 9), float(obs.place.aisle_width))


def goal_heading(obs: Observation) -> float:
    """The heading the AV should end with [rad]: the goal's, or its reverse for ``reverse`` (tail-in)."""
    h = float(obs.goal[2])
    return h + math.pi if obs.place.direction == "reverse" and obs.goal_kind == "spot" else h
