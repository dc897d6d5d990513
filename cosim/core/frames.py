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
from typing import Any

import numpy as np

from cosim.core.dynamics import wrap_angle


def compass_to_heading(angle_deg: float) -> float:
    """SUMO compass angle [deg, 0 = north, clockwise] → ENU heading [rad] in ``[-pi, pi)``."""
    return wrap_angle(math.radians(90.0 - angle_deg))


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


# --- road frame and lot frame --------------------------------------------------------------------------
# - **Road frame**: ``(s, d)`` [m] against a reference line (a polyline in ENU): ``s`` the arc length of
#   the point's projection onto the line, ``d`` the signed distance from it, positive to the left of the
#   direction of travel; a heading in this frame is relative to the line's heading at ``s``.
# - **Lot frame**: a segment's entry pose is the origin, x along the entry heading, y to its left (so a
#   straight segment's exit lies on the positive x axis): the frame a parking-lot model sees.


def _polyline(ref: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, unit directions, piece lengths and cumulative start arc lengths of a polyline."""
    pts = np.asarray(getattr(ref, "coords", ref), dtype=float)[:, :2]
    seg = np.diff(pts, axis=0)
    lengths = np.hypot(seg[:, 0], seg[:, 1])
    if len(pts) < 2 or not np.all(lengths > 0):
        raise ValueError("a reference line needs at least 2 points and no repeated consecutive points")
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    return pts, seg / lengths[:, None], lengths, starts


def _piece_at(starts: np.ndarray, s: float) -> int:
    """The piece that arc length ``s`` lies on (a vertex belongs to the piece it starts; clamped to the ends)."""
    return int(np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(starts) - 1))


def road_to_enu(ref: Any, s: float, d: float, dh: float = 0.0) -> tuple[float, float, float]:
    """Road frame ``(s, d, dh)`` against the reference line ``ref`` → ENU ``(x, y, h)``.

    ``ref`` is a shapely ``LineString`` or an ``[n, 2]`` array of ENU points [m]. ``s`` beyond the ends
    extrapolates along the first/last piece. ``h`` is the line's heading at ``s`` plus ``dh`` [rad].
    """
    pts, u, lengths, starts = _polyline(ref)
    i = _piece_at(starts, s)
    t = s - starts[i]
    ux, uy = u[i]
    x = pts[i, 0] + t * ux - d * uy
    y = pts[i, 1] + t * uy + d * ux
    return float(x), float(y), wrap(math.atan2(uy, ux) + dh)


def enu_to_road(ref: Any, x: float, y: float, h: float = 0.0) -> tuple[float, float, float]:
    """ENU ``(x, y, h)`` → road frame ``(s, d, dh)`` against ``ref``: projection onto the nearest piece.

    Inverse of :func:`road_to_enu` wherever the nearest point of the line is a perpendicular foot (not a
    vertex seen from the outside of a bend; on a finely sampled curve that wedge is a few centimetres).
    """
    pts, u, lengths, starts = _polyline(ref)
    rel = np.array([x, y]) - pts[:-1]
    raw = np.einsum("ij,ij->i", rel, u)
    t = np.clip(raw, 0.0, lengths)
    foot = pts[:-1] + t[:, None] * u
    dist = np.hypot(x - foot[:, 0], y - foot[:, 1])
    # at a vertex two pieces are equally near; the one whose perpendicular foot it is (not clipped) wins,
    # so that a point road_to_enu put on that piece's normal maps back to it
    clipped = (raw < -1e-9) | (raw > lengths + 1e-9)
    i = int(np.argmin(dist + 1e-9 * clipped))
    s = starts[i] + t[i]
    j = _piece_at(starts, s)
    if j != i and abs(raw[j] - (s - starts[j])) <= 1e-9:
        # s is the vertex where piece i ends, which road_to_enu reads as the start of piece j, and the point
        # lies on j's normal there too: measure d and dh against j, so that the pose maps back to itself
        i = j
    ux, uy = u[i]
    d = ux * (y - pts[i, 1]) - uy * (x - pts[i, 0])
    along = float(rel[i] @ u[i])
    if (i == 0 and along < 0) or (i == len(lengths) - 1 and along > lengths[i]):
        s = starts[i] + along  # beyond the ends: extrapolate, as road_to_enu does
    return float(s), float(d), wrap(h - math.atan2(uy, ux))


def enu_to_lot(origin: tuple[float, float, float], x: float, y: float, h: float) -> tuple[float, float, float]:
    """ENU pose → lot frame of the segment whose entry pose is ``origin = (x0, y0, h0)``."""
    x0, y0, h0 = origin
    c, s = math.cos(h0), math.sin(h0)
    dx, dy = x - x0, y - y0
    return c * dx + s * dy, -s * dx + c * dy, wrap(h - h0)


def lot_to_enu(origin: tuple[float, float, float], xl: float, yl: float, hl: float) -> tuple[float, float, float]:
    """Lot-frame pose → ENU; inverse of :func:`enu_to_lot`."""
    x0, y0, h0 = origin
    c, s = math.cos(h0), math.sin(h0)
    return x0 + c * xl - s * yl, y0 + s * xl + c * yl, wrap(hl + h0)


def velocity_enu_to_lot(origin: tuple[float, float, float], vx: float, vy: float) -> tuple[float, float]:
    """A velocity [m/s] from ENU into the lot frame of ``origin`` (rotation only)."""
    c, s = math.cos(origin[2]), math.sin(origin[2])
    return c * vx + s * vy, -s * vx + c * vy


def velocity_lot_to_enu(origin: tuple[float, float, float], vx: float, vy: float) -> tuple[float, float]:
    """A velocity [m/s] from the lot frame of ``origin`` into ENU; inverse of :func:`velocity_enu_to_lot`."""
    c, s = math.cos(origin[2]), math.sin(origin[2])
    return c * vx - s * vy, s * vx + c * vy


def wrap(h: float) -> float:
    """Wrap an angle [rad] into ``[-pi, pi)`` as a Python float."""
    return float(wrap_angle(h))
