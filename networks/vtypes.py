"""SUMO vehicle types of the human traffic and of the AV.

Sizes are body length x width [m]; SUMO reports a vehicle's position at its front bumper, so whoever
converts to a centre frame reads ``length`` from here (humans) or from
:class:`cosim.core.dynamics.VehicleParams` (the AV).
"""

from __future__ import annotations

from dataclasses import dataclass

from cosim.core.dynamics import VehicleParams


@dataclass(frozen=True)
class HumanType:
    """One human vehicle type as written into the route file's ``<vType>``."""

    vclass: str
    """SUMO ``vClass``."""
    length: float
    """Body length [m]."""
    width: float
    """Body width [m]."""
    min_gap: float
    """Longitudinal gap kept to the leader when standing [m] (SUMO ``minGap``)."""
    max_speed: float
    """Top speed [m/s]."""
    accel: float
    """Maximum acceleration [m/s²]."""
    decel: float
    """Comfortable deceleration [m/s²]."""
    max_speed_lat: float
    """Maximum lateral speed in the sublane model [m/s] (SUMO ``maxSpeedLat``)."""
    min_gap_lat: float
    """Lateral gap kept to neighbours at 50 km/h [m] (SUMO ``minGapLat``)."""
    gui_shape: str
    """sumo-gui ``guiShape``."""
    color: str
    """sumo-gui colour ``r,g,b`` (0-255)."""


HUMAN_TYPES: dict[str, HumanType] = {
    "car": HumanType("passenger", 4.5, 1.8, 2.0, 40.0, 2.6, 4.5, 1.0, 0.5, "passenger", "255,200,0"),
    "truck": HumanType("truck", 12.0, 2.5, 2.5, 25.0, 1.3, 4.0, 0.5, 0.6, "truck", "120,120,255"),
    "motorcycle": HumanType("motorcycle", 2.2, 0.8, 1.5, 40.0, 4.0, 7.0, 1.5, 0.3, "motorcycle", "255,80,80"),
    "bicycle": HumanType("bicycle", 1.8, 0.65, 0.5, 5.5, 1.2, 3.0, 1.0, 0.3, "bicycle", "200,80,255"),
}
"""The human types by name (``Flow.type`` / ``Parked.type``)."""

SUBLANE_ATTRS: dict[str, str] = {
    "latAlignment": "arbitrary",
    "lcSublane": "1.0",
    "lcPushy": "0.4",
    "lcAssertive": "1.5",
    "lcSigma": "0.2",
}
"""Lane-change model attributes shared by every human type.

``latAlignment="arbitrary"`` keeps a vehicle wherever it is in the wide lane instead of pulling it to the
centre, ``lcSigma`` [m] adds lateral imperfection, ``lcPushy`` lets it squeeze past slower vehicles in the
same lane: together the humans use the whole unmarked width.
"""

AV_TYPE_ID = "av"
"""``<vType id>`` of the autonomous vehicles."""
AV_PARAMS = VehicleParams()
"""The AV's body (4.5 x 1.8 m); the plant and the route file share it."""
AV_COLOR = "0,200,0"
"""sumo-gui colour of the AVs (green)."""
PARKED_PREFIX = "parked_"
"""``<vType id>`` prefix of parked humans: same body as the moving type, minGap 0.1 m so several can be
inserted into the aisle in one step before they jump into their spaces."""
