"""A straight two-way road without lane markings: one wide lane per direction, cut into short edges."""

from __future__ import annotations

import math

from shapely.geometry import box

from networks.geometry import Pose, Segment
from networks.network import NetSource, Network, PlainEdge, PlainNode

ROAD_SPEED = 13.89
"""Speed limit [m/s] (50 km/h)."""
LATERAL_RESOLUTION = 0.75
"""Default SUMO ``--lateral-resolution`` [m] for roads (docs/networks.md has the measurement)."""


def _cuts(length: float, piece: float) -> list[float]:
    """Return the cut positions ``0, piece, 2 piece, ..., length`` (the last piece may be shorter)."""
    if not (piece > 0 and length > 0):
        raise ValueError(f"length and piece must be positive, got {length!r}, {piece!r}")
    n = max(1, math.ceil(length / piece - 1e-9))
    return [min(i * piece, length) for i in range(n + 1)]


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
    if not (lane_width > 0 and speed > 0 and lateral_resolution > 0):
        raise ValueError("lane_width, speed and lateral_resolution must be positive")
    xs = _cuts(length, edge_length)
    nodes = tuple(PlainNode(f"n{i}", x, 0.0) for i, x in enumerate(xs))
    n = len(xs) - 1
    east = tuple(PlainEdge(f"e{i}", f"n{i}", f"n{i + 1}", lane_width, speed) for i in range(n))
    west = tuple(PlainEdge(f"w{i}", f"n{n - i}", f"n{n - i - 1}", lane_width, speed) for i in range(n))
    segments = []
    cuts = _cuts(length, segment_length)
    yc = -lane_width / 2
    for i, (x0, x1) in enumerate(zip(cuts[:-1], cuts[1:], strict=True)):
        segments.append(
            Segment(
                id=f"s{i}",
                index=i,
                polygon=box(x0, -lane_width, x1, 0.0),
                entry=Pose(x0, yc, 0.0),
                exit_pose=Pose(x1, yc, 0.0),
                exit_width=lane_width,
                s_start=x0,
                s_end=x1,
                extra={"carriageway": box(x0, -lane_width, x1, lane_width)},
            )
        )
    return Network(
        name=name,
        description=(
            f"{length:g} m straight two-way road, no lane markings: one {lane_width:g} m lane per direction, "
            f"{edge_length:g} m edges, sublane model at {lateral_resolution:g} m"
        ),
        kind="road",
        boundary=box(0.0, -lane_width, length, lane_width),
        lot=None,
        segments=tuple(segments),
        av_route=tuple(e.id for e in east),
        lateral_resolution=lateral_resolution,
        flows_from_to={"east": (east[0].id, east[-1].id), "west": (west[0].id, west[-1].id)},
        source=NetSource(nodes, east + west),
    )
