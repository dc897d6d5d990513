"""Roads without lane markings from parameters: length, curvature, width, layout, narrowing, shoulder parking.

Frame: ENU metres. Every road has a reference line (``Network.reference_line``) in the AV's direction of
travel ("eastbound" below, whatever its heading); the road frame ``(s, d)`` of :mod:`cosim.core.frames` is
measured against it, ``d`` positive to the left. Layouts:

- ``two-lane``: one wide lane per direction, the AV's on ``d`` in ``[-w, 0]``, the oncoming one on
  ``[0, w]`` (two SUMO edges per piece; a SUMO vehicle never crosses the centre line).
- ``shared``: one carriageway of width ``W`` used by both directions: a pair of SUMO ``bidi`` edges with
  the same geometry, so the sublane model lets each direction spread over the whole width and both see
  each other as oncoming traffic. The AV's segments cover the right half ``[-W/2, 0]``.
- ``one-way``: one carriageway ``[-W/2, W/2]``, eastbound only; segments cover all of it.

SUMO edges are at most ``edge_length`` long: the sublane model's cost grows with the vehicles per edge.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np
from shapely.geometry import LineString

from cosim.core import frames
from networks.geometry import Spot
from networks.network import NetSource, Network, PlainEdge, PlainNode, RoadsideSpot
from networks.segmenter import segment_road
from networks.vtypes import HUMAN_TYPES

ROAD_SPEED = 13.89
"""Speed limit [m/s] (50 km/h)."""
LATERAL_RESOLUTION = 0.75
"""Default SUMO ``--lateral-resolution`` [m] for roads (docs/networks.md has the measurement)."""
ARC_STEP = math.radians(2.0)
"""Angle [rad] of one straight piece of an arc (a 100 m radius gives 3.5 m chords, 1.5 cm sagitta)."""
SHOULDER_GAP = 0.2
"""Distance [m] between a shoulder-parked car's side and the road's edge."""

Layout = Literal["two-lane", "shared", "one-way"]


def _cuts(length: float, piece: float) -> list[float]:
    """Return the cut positions ``0, piece, 2 piece, ..., length`` (the last piece may be shorter)."""
    if not (piece > 0 and length > 0):
        raise ValueError(f"length and piece must be positive, got {length!r}, {piece!r}")
    n = max(1, math.ceil(length / piece - 1e-9))
    return [min(i * piece, length) for i in range(n + 1)]


def reference_line(
    pieces: Sequence[tuple[float, float]], start: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> LineString:
    """Chain straight pieces and arcs into a polyline.

    ``pieces`` are ``(length [m], curvature [1/m])``: curvature 0 is straight, positive turns left. Arcs
    become chords of :data:`ARC_STEP`. ``start`` is ``(x, y, heading)`` [m, m, rad].
    """
    x, y, h = start
    pts = [(x, y)]
    for length, kappa in pieces:
        if not length > 0:
            raise ValueError(f"a piece of road needs a positive length, got {length!r}")
        if kappa == 0:
            x, y = x + length * math.cos(h), y + length * math.sin(h)
            pts.append((x, y))
            continue
        r = 1.0 / kappa
        turn = length * kappa
        n = max(1, math.ceil(abs(turn) / ARC_STEP))
        for _ in range(n):
            dh = turn / n
            chord = 2 * r * math.sin(dh / 2)
            x, y = x + chord * math.cos(h + dh / 2), y + chord * math.sin(h + dh / 2)
            h += dh
            pts.append((x, y))
    return LineString(pts)


def _piecewise(base: float, narrowing: tuple[float, float, float] | None) -> Callable[[float], float]:
    if narrowing is None:
        return lambda _s: base
    a, b, w = narrowing
    return lambda s: w if a <= s < b else base


def road_network(
    name: str,
    line: LineString,
    *,
    layout: Layout = "two-lane",
    width: float = 6.0,
    edge_length: float = 100.0,
    segment_length: float = 100.0,
    narrowing: tuple[float, float, float] | None = None,
    shoulder: Sequence[float] = (),
    speed: float = ROAD_SPEED,
    lateral_resolution: float = LATERAL_RESOLUTION,
    description: str = "",
) -> Network:
    """Make a road along ``line`` (the AV's direction of travel).

    ``width`` [m] is the AV's lane for ``two-lane`` (each direction gets one), the whole carriageway for
    ``shared`` and ``one-way``. ``narrowing = (s_from, s_to, width)`` narrows the AV's lane (two-lane) or
    the carriageway (shared, one-way) on ``[s_from, s_to)`` [m]; SUMO gets edges cut at both ends.
    ``shoulder`` lists arc lengths [m] of places ``P0, P1, ...`` on the right edge of the AV's band where
    a ``Parked`` car stands on the lane. ``ValueError`` if a lane is narrower than the AV plus margins, a
    segment is shorter than the AV, or a shoulder place lies off the road.
    """
    if layout not in ("two-lane", "shared", "one-way"):
        raise ValueError(f"layout {layout!r} unknown; layouts: two-lane, shared, one-way")
    if not (width > 0 and speed > 0 and lateral_resolution > 0):
        raise ValueError("width, speed and lateral_resolution must be positive")
    total = float(line.length)
    coords = np.asarray(line.coords, dtype=float)
    if narrowing is not None:
        a, b, w = narrowing
        if not (0 <= a < b <= total and w > 0):
            raise ValueError(
                f"narrowing needs 0 <= s_from < s_to <= {total:.1f} and a positive width, got {narrowing!r}"
            )
    w_av = _piecewise(width, narrowing)  # the AV's lane / the carriageway, as a function of s
    if layout == "two-lane":
        left, right, lane_d = (lambda _s: 0.0), (lambda s: -w_av(s)), (lambda s: -w_av(s) / 2)
    elif layout == "shared":
        left, right, lane_d = (lambda _s: 0.0), (lambda s: -w_av(s) / 2), (lambda _s: 0.0)
    else:
        left, right, lane_d = (lambda s: w_av(s) / 2), (lambda s: -w_av(s) / 2), (lambda _s: 0.0)
    breaks = [] if narrowing is None else [narrowing[0], narrowing[1]]
    # whole lanes first: a lane narrower than the AV is bad input even where the AV's band is a half
    lane_left = left if layout != "shared" else (lambda s: w_av(s) / 2)
    segment_road(line, left=lane_left, right=right, seg_length=total, breaks=breaks, prefix="lane")
    segments = segment_road(line, left=left, right=right, seg_length=segment_length, breaks=breaks)
    cuts = sorted(set(_cuts(total, edge_length)) | set(breaks))
    vertex_s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(coords, axis=0).T))])
    nodes = tuple(PlainNode(f"n{i}", *frames.road_to_enu(coords, c, 0.0)[:2]) for i, c in enumerate(cuts))
    n = len(cuts) - 1

    def shape(i: int) -> tuple[tuple[float, float], ...]:
        inside = (vertex_s > cuts[i] + 1e-6) & (vertex_s < cuts[i + 1] - 1e-6)
        return tuple((float(x), float(y)) for x, y in coords[inside])

    spread = "right" if layout == "two-lane" else "center"
    east = tuple(
        PlainEdge(
            f"e{i}",
            f"n{i}",
            f"n{i + 1}",
            w_av((cuts[i] + cuts[i + 1]) / 2),
            speed,
            spread,
            shape(i),
            layout == "shared",
        )
        for i in range(n)
    )
    west: tuple[PlainEdge, ...] = ()
    if layout != "one-way":
        west = tuple(
            PlainEdge(
                f"w{i}",
                f"n{n - i}",
                f"n{n - i - 1}",
                width if layout == "two-lane" else east[n - 1 - i].width,
                speed,
                spread,
                shape(n - 1 - i)[::-1],
                layout == "shared",
            )
            for i in range(n)
        )
    outer_left = (lambda _s: width) if layout == "two-lane" else lane_left
    (whole,) = segment_road(line, left=outer_left, right=right, seg_length=total, breaks=breaks, prefix="road")
    roadside = []
    car = HUMAN_TYPES["car"]
    for k, s in enumerate(shoulder):
        if not (car.length / 2 <= s <= total - car.length / 2):
            raise ValueError(f"shoulder place at s = {s!r} m is off the road (0..{total:.1f} m)")
        d = right(s) + car.width / 2 + SHOULDER_GAP
        x, y, h = frames.road_to_enu(coords, s, d)
        j = max(i for i in range(n) if cuts[i] <= s)
        lane_pts = [
            frames.road_to_enu(coords, c, lane_d(s))[:2]
            for c in (cuts[j], *vertex_s[(vertex_s > cuts[j]) & (vertex_s < cuts[j + 1])], cuts[j + 1])
        ]
        pos = LineString(lane_pts).project(LineString([(x, y), (x, y)]).centroid)
        roadside.append(
            RoadsideSpot(
                Spot(f"P{k}", x, y, h, car.width + 2 * SHOULDER_GAP, car.length + 1.0), f"e{j}_0", pos, d - lane_d(s)
            )
        )
    flows = {"east": (east[0].id, east[-1].id)}
    if west:
        flows["west"] = (west[0].id, west[-1].id)
    return Network(
        name=name,
        description=description or f"{total:g} m {layout} road without lane markings, {width:g} m",
        kind="road",
        boundary=whole.polygon,
        lot=None,
        segments=segments,
        av_route=tuple(e.id for e in east),
        lateral_resolution=lateral_resolution,
        flows_from_to=flows,
        source=NetSource(nodes, east + west),
        reference_line=line,
        roadside=tuple(roadside),
        depart_pos_lat="right" if layout == "shared" else "random",
    )


def unmarked_road(
    name: str = "unmarked-road",
    length: float = 1000.0,
    lane_width: float = 6.0,
    edge_length: float = 100.0,
    segment_length: float = 100.0,
    speed: float = ROAD_SPEED,
    lateral_resolution: float = LATERAL_RESOLUTION,
) -> Network:
    """Make a straight road from x = 0 to x = ``length`` along y = 0, one ``lane_width`` lane per direction.

    Eastbound (the AV's direction) drives on y in [-lane_width, 0], westbound on [0, lane_width]. SUMO
    edges ``e0, e1, ...`` (eastbound) and ``w0, w1, ...`` (westbound, ``w0`` starting at the east end) are
    ``edge_length`` long: the sublane model's cost grows with the vehicles on one edge.

    Segments ``s0, s1, ...`` cut the eastbound lane into ``segment_length`` pieces; entry and exit poses are
    the lane centre on the piece's west and east edges, heading east. The full-width piece of the
    carriageway is in ``segment.extra["carriageway"]``.
    """
    from shapely.geometry import box

    if not length > 0:
        raise ValueError(f"length must be positive, got {length!r}")
    net = road_network(
        name,
        LineString([(0.0, 0.0), (float(length), 0.0)]),
        width=lane_width,
        edge_length=edge_length,
        segment_length=segment_length,
        speed=speed,
        lateral_resolution=lateral_resolution,
        description=(
            f"{length:g} m straight two-way road, no lane markings: one {lane_width:g} m lane per direction, "
            f"{edge_length:g} m edges, sublane model at {lateral_resolution:g} m"
        ),
    )
    for seg in net.segments:
        seg.extra["carriageway"] = box(seg.s_start, -lane_width, seg.s_end, lane_width)
    return net
