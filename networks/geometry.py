"""Shapely geometry of lots and road segments, shared by the simulator and the controllers.

Frame: SUMO network coordinates = ENU, metres (netconvert runs with ``--offset.disable-normalization``
so these numbers are the ``.net.xml`` coordinates). Headings [rad] counter-clockwise from east.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
from numpy.typing import ArrayLike
from shapely.geometry import Polygon, box
from shapely.geometry.base import BaseGeometry

from cosim.core.bus import Place
from cosim.core.dynamics import wrap_angle


@dataclass(frozen=True)
class Pose:
    """A planar pose: position [m] and heading [rad]."""

    x: float
    y: float
    h: float


@dataclass(frozen=True)
class Spot:
    """A parking space.

    ``h`` is the heading of a car parked front-in (from the aisle into the space); a car parked
    back-in faces ``h + pi``. Both count as parked: the goal is the spot's axis either way.
    """

    id: str
    x: float
    """Centre x [m]."""
    y: float
    """Centre y [m]."""
    h: float
    """Axis heading [rad], aisle → space."""
    width: float = 3.0
    """Across the axis [m]."""
    depth: float = 5.5
    """Along the axis [m]."""

    @property
    def pose(self) -> Pose:
        """The front-in parked pose."""
        return Pose(self.x, self.y, self.h)

    def polygon(self) -> Polygon:
        """Return the space's rectangle."""
        c, s = math.cos(self.h), math.sin(self.h)
        hd, hw = self.depth / 2, self.width / 2
        corners = ((hd, -hw), (hd, hw), (-hd, hw), (-hd, -hw))
        return Polygon([(self.x + c * a - s * b, self.y + s * a + c * b) for a, b in corners])


@dataclass(frozen=True)
class Lot:
    """A walled parking lot: the drivable area and its spaces."""

    name: str
    boundary: Polygon
    """Drivable area; leaving it means hitting the wall [m]."""
    spots: tuple[Spot, ...]
    aisle_y: float
    """y of the aisle's centre line [m] (the SUMO edge runs along it)."""
    aisle_width: float
    """Width of the aisle between the two rows [m]."""

    def spot(self, spot_id: str) -> Spot:
        """Return the spot called ``spot_id``; ``KeyError`` naming the known ids otherwise."""
        for s in self.spots:
            if s.id == spot_id:
                return s
        raise KeyError(f"lot {self.name!r} has no spot {spot_id!r}; spots: {[s.id for s in self.spots]}")


@dataclass(frozen=True)
class Segment:
    """One piece of road treated as a parking lot whose "spot" is the exit.

    The exit is the segment's far edge; ``exit_pose`` is its midpoint with the road's heading there.
    """

    id: str
    index: int
    polygon: Polygon
    """Drivable area of the segment [m]."""
    entry: Pose
    exit_pose: Pose
    exit_width: float
    """Width of the exit edge [m]."""
    s_start: float = 0.0
    """Arc length along the road's reference line where the segment starts [m]."""
    s_end: float = 0.0
    """Arc length where it ends [m]."""
    extra: dict = field(default_factory=dict, compare=False)
    kind: str = "edge"
    """``edge`` (a piece of road) or ``junction`` (a crossing from one edge to the next)."""


PARK_POSITION_TOL = 0.75
"""Parked: the centre is within this distance of the spot centre [m]."""
PARK_HEADING_TOL = math.radians(15.0)
"""Parked: the heading is within this angle of the spot axis, either way [rad]."""
PARK_SPEED_TOL = 0.5
"""Parked: the speed is at most this [m/s]."""


def goal_errors(
    x: float, y: float, h: float, goal: tuple[float, float, float], either_way: bool, direction: str = "forward"
) -> tuple[float, float]:
    """Position error [m] and heading error [rad] to a goal pose ``(x, y, h)``.

    ``either_way``: the goal heading counts along its axis in both directions (a spot: front-in or back-in).
    Otherwise ``direction`` ``forward`` measures it to ``h``, ``reverse`` to ``h + pi`` (a spot tail-in).
    """
    pos = math.hypot(x - goal[0], y - goal[1])
    dh = abs(wrap_angle(h - goal[2]))
    if either_way:
        return pos, min(dh, math.pi - dh)
    return pos, (math.pi - dh if direction == "reverse" else dh)


def parked(x: float, y: float, h: float, speed: float, spot: tuple[float, float, float],
           direction: str = "either") -> bool:
    """The success test of parking (both the simulator's and the controllers'): in the spot, on its axis, at rest.

    ``direction``: ``either`` way, nose-in ``forward`` or tail-in ``reverse`` (``spot[2]`` points aisle → space).
    """
    pos, dh = goal_errors(x, y, h, spot, direction == "either", direction)
    return pos <= PARK_POSITION_TOL and dh <= PARK_HEADING_TOL and abs(speed) <= PARK_SPEED_TOL


def parking_lot(
    name: str,
    spots_per_row: int,
    spot_width: float = 3.0,
    spot_depth: float = 5.5,
    aisle_width: float = 8.0,
    end_margin: float = 6.0,
    rows: int = 2,
    angle: float = 90.0,
) -> Lot:
    """Make a lot with one or two rows of spaces facing one aisle (the paper's Fig. 7 at ``angle = 90``).

    Lower-left corner at (0, 0). Bottom row ids ``B0..``, top row ``T0..`` (``rows == 2``), left to right.
    ``angle`` [deg] between the aisle (driven eastwards) and the spots' axes: 90 perpendicular, 60 or 45
    angled, so a car driving east turns into a spot by ``angle`` (right into the bottom row, left into the
    top one); angled spots are side by side along their long sides, ``spot_width / sin(angle)`` apart.
    """
    if rows not in (1, 2):
        raise ValueError(f"a lot has 1 or 2 rows of spots, got {rows!r}")
    if not 0 < angle <= 90:
        raise ValueError(f"spot angle must be in (0, 90] degrees, got {angle!r}")
    if angle == 90:
        width = 2 * end_margin + spots_per_row * spot_width
        height = rows * spot_depth + aisle_width
        spots = []
        sides = (("B", spot_depth / 2, -math.pi / 2), ("T", height - spot_depth / 2, math.pi / 2))[:rows]
        for row, y, h in sides:
            for i in range(spots_per_row):
                x = end_margin + (i + 0.5) * spot_width
                spots.append(Spot(f"{row}{i}", x, y, h, spot_width, spot_depth))
        return Lot(name, box(0.0, 0.0, width, height), tuple(spots), spot_depth + aisle_width / 2, aisle_width)
    a = math.radians(angle)
    pitch = spot_width / math.sin(a)
    span = spot_depth * math.cos(a) + spot_width * math.sin(a)  # one spot's extent along the aisle
    band = spot_depth * math.sin(a) + spot_width * math.cos(a)  # and across it
    width = 2 * end_margin + (spots_per_row - 1) * pitch + span
    height = rows * band + aisle_width
    spots = []
    for row, y, h in (("B", band / 2, -a), ("T", height - band / 2, a))[:rows]:
        for i in range(spots_per_row):
            spots.append(Spot(f"{row}{i}", end_margin + span / 2 + i * pitch, y, h, spot_width, spot_depth))
    return Lot(name, box(0.0, 0.0, width, height), tuple(spots), band + aisle_width / 2, aisle_width)


def _corners(xp: Any, x: Any, y: Any, h: Any, length: Any, width: Any) -> tuple:
    """Corners ``(x, y)`` of a footprint: front-right, front-left, rear-left, rear-right (counter-clockwise).

    ``xp`` is :mod:`math` for one vehicle or :mod:`numpy` for arrays: the same arithmetic either way.
    """
    c, s = xp.cos(h), xp.sin(h)
    hl, hw = 0.5 * length, 0.5 * width
    lc, ls, wc, ws = hl * c, hl * s, hw * c, hw * s
    front_right, front_left = (x + lc + ws, y + ls - wc), (x + lc - ws, y + ls + wc)
    return front_right, front_left, (x - lc - ws, y - ls + wc), (x - lc + ws, y - ls - wc)


def vehicle_polygon(x: float, y: float, h: float, length: float, width: float) -> Polygon:
    """Footprint rectangle of a vehicle centred at (x, y) with heading h."""
    return shapely.polygons(_corners(math, float(x), float(y), float(h), float(length), float(width)))


def footprints(x: ArrayLike, y: ArrayLike, h: ArrayLike, length: ArrayLike, width: ArrayLike) -> np.ndarray:
    """Footprint rectangles of many vehicles at once, as an array of shapely Polygons.

    Vectorised: one call for all vehicles is far cheaper than one :func:`vehicle_polygon` each.
    """
    x, y, h = np.asarray(x, dtype=float), np.asarray(y, dtype=float), np.asarray(h, dtype=float)
    length, width = np.asarray(length, dtype=float), np.asarray(width, dtype=float)
    corners = _corners(np, x, y, h, length, width)
    coords = np.empty((*np.broadcast(x, y, h, length, width).shape, 4, 2))
    for i, (cx, cy) in enumerate(corners):
        coords[..., i, 0], coords[..., i, 1] = cx, cy
    return np.atleast_1d(shapely.polygons(coords))


def boundary_coords(poly: BaseGeometry) -> np.ndarray:
    """Exterior ring of a polygon as ``[n, 2]`` (closing point dropped), for the bus."""
    return np.asarray(poly.exterior.coords, dtype=float)[:-1]


def lot_place(lot: Lot, spot: Spot | str, direction: str = "either") -> Place:
    """The bus's :class:`~cosim.core.bus.Place` of ``spot`` (or the spot of that id).

    Its polygon, its mouth (the side toward the aisle: the polygon's last two corners), the aisle and
    ``direction``; the built-in lots have no obstacles.
    """
    s = lot.spot(spot) if isinstance(spot, str) else spot
    ring = tuple((float(x), float(y)) for x, y in list(s.polygon().exterior.coords)[:-1])
    x0, _, x1, _ = lot.boundary.bounds
    lo, hi = lot.aisle_y - lot.aisle_width / 2, lot.aisle_y + lot.aisle_width / 2
    return Place(ring, ring[2:4], float(lot.aisle_width), ((x0, lo), (x1, lo), (x1, hi), (x0, hi)), (), direction)


def segment_place(seg: Segment) -> Place:
    """The :class:`~cosim.core.bus.Place` of a road segment: its polygon, its exit edge as the mouth."""
    e, hw = seg.exit_pose, seg.exit_width / 2
    nx, ny = -math.sin(e.h) * hw, math.cos(e.h) * hw
    ring = tuple((float(x), float(y)) for x, y in list(seg.polygon.exterior.coords)[:-1])
    return Place(ring, ((e.x - nx, e.y - ny), (e.x + nx, e.y + ny)), float(seg.exit_width), ring, (), "either")
