"""Cut a road into segments and present the AV's current segment as a parking lot (pure, no SUMO).

Frames (:mod:`cosim.core.frames`): ENU metres; the road frame ``(s, d)`` against the road's reference line
(``s`` arc length, ``d`` positive left of the direction of travel); the lot frame with the segment's entry
pose as origin.

- :func:`segment_road` turns a reference line and the drivable lateral band ``[right(s), left(s)]`` into
  consecutive :class:`~networks.geometry.Segment` s whose exit pose follows the road's heading.
- :func:`lot_view` is the lot the AV sees in its segment: the boundary, a goal pose on the exit edge placed
  laterally where it is free of neighbours, and the neighbours within reach with their velocities.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from cosim.core import frames
from cosim.core.bus import Vehicle
from networks.geometry import Pose, Segment, footprints
from networks.vtypes import AV_PARAMS

__all__ = ["LotView", "Neighbour", "lot_view", "segment_road"]

LATERAL_MARGIN = 0.3
"""Clearance [m] the AV needs on each side: a road (or a narrowing) narrower than the AV's width plus
twice this is rejected."""
SAMPLE_STEP = 2.0
"""Largest distance [m] between two boundary points of a segment polygon along the reference line."""

Offset = float | Callable[[float], float]
"""A lateral offset [m] from the reference line, constant or a function of the arc length ``s`` [m]."""


def _offset(o: Offset) -> Callable[[float], float]:
    return o if callable(o) else (lambda _s, v=float(o): v)


def segment_road(
    line: LineString,
    width: float | None = None,
    *,
    left: Offset | None = None,
    right: Offset | None = None,
    seg_length: float = 100.0,
    breaks: Sequence[float] = (),
    av_length: float = AV_PARAMS.length,
    av_width: float = AV_PARAMS.width,
    margin: float = LATERAL_MARGIN,
    prefix: str = "s",
) -> tuple[Segment, ...]:
    """Cut the band ``right(s) <= d <= left(s)`` along ``line`` into segments of ``seg_length``.

    Give either ``width`` (a band centred on the line) or both ``left`` and ``right`` (offsets [m], positive
    left of the direction of travel; constants or functions of ``s``). ``breaks`` lists the ``s`` [m] where
    an offset jumps (a narrowing made of edges of different widths), so the polygon steps there instead of
    slanting. The last piece is merged into the one before when it would be shorter than the AV.

    Each segment's entry/exit pose is the middle of its entry/exit edge with the line's heading there;
    ``exit_width`` is the band's width at the exit. ``ValueError`` if the band is narrower than
    ``av_width + 2 margin`` anywhere, a segment is shorter than the AV, or the band folds over itself
    (an offset larger than the curve's radius).
    """
    if width is not None:
        if left is not None or right is not None:
            raise ValueError("give either width or left/right offsets, not both")
        left, right = width / 2, -width / 2
    if left is None or right is None:
        raise ValueError("segment_road needs width, or both left and right offsets")
    lf, rf = _offset(left), _offset(right)
    total = float(line.length)
    if not (seg_length >= av_length):
        raise ValueError(f"segment length {seg_length!r} m is shorter than the AV ({av_length:g} m)")
    if total < av_length:
        raise ValueError(f"road of {total:.2f} m is shorter than the AV ({av_length:g} m)")
    cuts = [min(i * seg_length, total) for i in range(math.ceil(total / seg_length - 1e-9) + 1)]
    if len(cuts) > 2 and cuts[-1] - cuts[-2] < av_length:
        del cuts[-2]
    coords = np.asarray(line.coords, dtype=float)
    vertex_s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(coords, axis=0).T))])
    need = av_width + 2 * margin
    segments = []
    for i, (s0, s1) in enumerate(zip(cuts[:-1], cuts[1:], strict=True)):
        inner = [float(v) for v in vertex_s if s0 < v < s1]
        # offsets may vary with s: sample them, but not right next to a vertex, where the two pieces'
        # normals differ and a sample on the inside of a bend would cross the mitred vertex point
        grid = np.linspace(s0, s1, max(2, math.ceil((s1 - s0) / SAMPLE_STEP) + 1)).tolist()
        ss = {g for g in grid if g in (s0, s1) or all(abs(g - v) > 0.5 for v in inner)} | set(inner)
        for b in breaks:
            if s0 < b < s1:
                ss |= {b - 1e-6, b + 1e-6}
        ss_sorted = sorted(ss)
        for s in ss_sorted:
            w = lf(s) - rf(s)
            if w < need - 1e-9:
                raise ValueError(
                    f"road band is {w:.2f} m wide at s = {s:.1f} m: narrower than the AV ({av_width:g} m) "
                    f"plus {margin:g} m on each side"
                )
        lpts = _band_points(coords, vertex_s, ss_sorted, [lf(s) for s in ss_sorted])
        rpts = _band_points(coords, vertex_s, ss_sorted, [rf(s) for s in ss_sorted])
        # drop the collinear samples of straight stretches (the bus carries these vertices every step)
        poly = Polygon(lpts + rpts[::-1]).simplify(1e-4, preserve_topology=True)
        if not poly.is_valid:
            raise ValueError(f"segment {prefix}{i} folds over itself: a lateral offset exceeds the curve's radius")
        segments.append(
            Segment(
                id=f"{prefix}{i}",
                index=i,
                polygon=poly,
                entry=_pose_at(coords, vertex_s, s0, (lf(s0) + rf(s0)) / 2),
                exit_pose=_pose_at(coords, vertex_s, s1, (lf(s1) + rf(s1)) / 2),
                exit_width=lf(s1) - rf(s1),
                s_start=s0,
                s_end=s1,
                extra={"left": lf(s1), "right": rf(s1)},
            )
        )
    return tuple(segments)


def _band_points(coords: np.ndarray, vertex_s: np.ndarray, ss: list[float], ds: list[float]) -> list[tuple]:
    """Return the points ``(s, d)`` (vectorised :func:`_pose_at`: perpendicular offsets, mitres at vertices)."""
    sa, da = np.asarray(ss), np.asarray(ds)
    seg = np.diff(coords, axis=0)
    u = seg / np.hypot(seg[:, 0], seg[:, 1])[:, None]
    i = np.clip(np.searchsorted(vertex_s, sa, side="right") - 1, 0, len(seg) - 1)
    t = sa - vertex_s[i]
    pts = coords[i] + t[:, None] * u[i] + da[:, None] * np.stack([-u[i, 1], u[i, 0]], -1)
    out = [tuple(p) for p in pts.tolist()]
    for k, s in enumerate(ss):
        j = np.flatnonzero(np.abs(vertex_s - s) < 1e-9)
        if len(j) and 0 < j[0] < len(coords) - 1:
            p = _pose_at(coords, vertex_s, s, ds[k])
            out[k] = (p.x, p.y)
    return out


def _pose_at(coords: np.ndarray, vertex_s: np.ndarray, s: float, d: float) -> Pose:
    """Return the pose at ``(s, d)``.

    At an interior vertex of the line the heading bisects the two pieces and the point is the mitre (on
    both pieces' offset lines), so the exit of one segment is exactly the entry of the next.
    """
    k = np.flatnonzero(np.abs(vertex_s - s) < 1e-9)
    if len(k) and 0 < k[0] < len(coords) - 1:
        j = int(k[0])
        a, b = coords[j] - coords[j - 1], coords[j + 1] - coords[j]
        turn = frames.wrap(math.atan2(b[1], b[0]) - math.atan2(a[1], a[0]))
        h = math.atan2(a[1], a[0]) + 0.5 * turn
        m = d / math.cos(turn / 2)
        return Pose(float(coords[j, 0] - m * math.sin(h)), float(coords[j, 1] + m * math.cos(h)), frames.wrap(h))
    return Pose(*frames.road_to_enu(coords, s, d))


@functools.lru_cache(maxsize=64)
def _goal_offsets(half: float, samples: int) -> np.ndarray:
    """Lateral offsets [m] of the goal candidates across an exit, closest to the middle first."""
    offsets = np.linspace(-half, half, max(1, samples)) if half > 0 else np.zeros(1)
    out = np.array(sorted(offsets.tolist(), key=lambda o: (abs(o), o)))
    out.flags.writeable = False  # shared by every call
    return out


class VehicleLike(Protocol):
    """What :func:`lot_view` reads of another vehicle (ENU centre frame)."""

    id: str
    x: float
    y: float
    vx: float
    vy: float
    h: float
    length: float
    width: float


Neighbour = Vehicle
"""Another vehicle of the lot: the bus's own record (id, kind, x, y, vx, vy, h, length, width)."""


@dataclass(frozen=True)
class LotView:
    """The AV's segment seen as a parking lot whose spot is on the exit edge."""

    boundary: Polygon
    """Drivable area: the segment's polygon [m]."""
    origin: Pose
    """The segment's entry pose: origin of the lot frame (:func:`cosim.core.frames.enu_to_lot`)."""
    goal: Pose
    """Goal pose on the exit edge, heading along the road there [m, rad]."""
    goal_offset: float
    """Lateral offset of ``goal`` from the exit's middle, positive left [m]."""
    goal_free: bool
    """False if no lateral position on the exit was free: ``goal`` is then the exit's middle."""
    neighbours: tuple[Neighbour, ...]
    """Vehicles within ``reach`` of the AV, nearest first."""


def lot_view(
    segment: Segment,
    av_state: Sequence[float],
    others: Sequence[VehicleLike],
    reach: float = 60.0,
    *,
    av_length: float = AV_PARAMS.length,
    av_width: float = AV_PARAMS.width,
    margin: float = 0.5,
    samples: int = 15,
) -> LotView:
    """Build the lot of ``segment`` for an AV in state ``av_state = [x, y, vx, vy, h]`` (ENU centre).

    ``others`` are objects with ``id, x, y, vx, vy, h, length, width`` (and optionally ``kind``), e.g.
    :class:`cosim.core.bus.Vehicle`. The goal: ``samples`` lateral offsets across the exit edge (keeping the AV
    ``margin`` [m] inside it); an offset is free when an AV footprint there, grown by ``margin``, touches
    no neighbour's footprint now nor at the AV's arrival (constant-velocity prediction over the AV's
    distance to the exit at its current speed, at least 1 m/s, at most 10 s); the free offset closest to
    the exit's middle wins.
    """
    x, y, vx, vy = (float(v) for v in av_state[:4])
    near = []
    for o in others:
        dist = math.hypot(o.x - x, o.y - y)
        if dist <= reach:
            if not isinstance(o, Neighbour):
                o = Neighbour(o.id, getattr(o, "kind", "human"), o.x, o.y, o.vx, o.vy, o.h, o.length, o.width)
            near.append((dist, o))
    near.sort(key=lambda t: (t[0], t[1].id))
    neighbours = tuple(n for _, n in near)
    e = segment.exit_pose
    t_arrive = min(10.0, math.hypot(e.x - x, e.y - y) / max(1.0, math.hypot(vx, vy)))
    half = max(0.0, segment.exit_width / 2 - av_width / 2 - margin)
    offsets = _goal_offsets(half, samples)
    nx, ny = -math.sin(e.h), math.cos(e.h)
    off, free = float(offsets[0]), True
    if neighbours:
        nb = np.array([(n.x, n.y, n.vx, n.vy, n.h, n.length, n.width) for n in neighbours])
        # each neighbour now and at the AV's arrival: x, y, h, length, width
        obstacles = np.concatenate([nb[:, [0, 1, 4, 5, 6]], nb[:, [0, 1, 4, 5, 6]]])
        obstacles[len(nb) :, 0] += nb[:, 2] * t_arrive
        obstacles[len(nb) :, 1] += nb[:, 3] * t_arrive
        # the candidates (the AV's footprint at each offset, grown by the margin on every side) all lie in
        # one rectangle around the exit's middle: only obstacles whose bounding circles reach it can touch one
        cand_l, cand_w = av_length + 2 * margin, av_width + 2 * margin
        dx, dy = obstacles[:, 0] - e.x, obstacles[:, 1] - e.y
        radius = 0.5 * np.hypot(obstacles[:, 3], obstacles[:, 4]) + 1e-6
        along, across = np.abs(ny * dx - nx * dy), np.abs(nx * dx + ny * dy)
        close = (along < cand_l / 2 + radius) & (across < half + cand_w / 2 + radius)
        if close.any():
            cands = footprints(e.x + offsets * nx, e.y + offsets * ny, e.h, cand_l, cand_w)
            hit = shapely.intersects(cands[:, None], footprints(*obstacles[close].T)[None, :]).any(axis=1)
            off, free = (float(offsets[int(np.argmin(hit))]), True) if not hit.all() else (0.0, False)
    return LotView(
        boundary=segment.polygon,
        origin=segment.entry,
        goal=Pose(e.x + off * nx, e.y + off * ny, e.h),
        goal_offset=off,
        goal_free=free,
        neighbours=neighbours,
    )
