"""Frame conversions, all in one place.

Frames:
- **SUMO**: position of the *front bumper centre* [m] in network coordinates; ``angle`` in compass
  degrees (0 = north, clockwise).
- **ENU centre**: position of the vehicle's *centre* [m] in the same network coordinates (x east,
  y north); heading ``h`` [rad] counter-clockwise from east. Everything outside the SUMO adapter
  (plant, bus, controllers, recorder) uses this frame.
"""

from __future__ import annotations

import math


def compass_to_heading(angle_deg: float) -> float:
    """SUMO compass angle [deg, 0 = north, clockwise] → ENU heading [rad] in ``[-pi, pi)``."""
    h = math.radians(90.0 - angle_deg)
    return (h + math.pi) % (2 * math.pi) - math.pi


def heading_to_compass(h: float) -> float:
    """ENU heading [rad] → SUMO compass angle [deg] in ``[0, 360)``."""
    return (90.0 - math.degrees(h)) % 360.0


def sumo_to_centre(x_front: float, y_front: float, angle_deg: float, length: float) -> tuple[float, float, float]:
    """SUMO front-bumper pose → ENU centre pose ``(x, y, h)``."""
    h = compass_to_heading(angle_deg)
    return x_front - 0.5 * length * math.cos(h), y_front - 0.5 * length * math.sin(h), h


def centre_to_sumo(x: float, y: float, h: float, length: float) -> tuple[float, float, float]:
    """ENU centre pose → SUMO front-bumper pose ``(x_front, y_front, angle_deg)``."""
    return x + 0.5 * length * math.cos(h), y + 0.5 * length * math.sin(h), heading_to_compass(h)
