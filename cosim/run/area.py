"""Where the AVs may drive: the drivable area (for boundary contacts) and each AV's observed boundary."""

from __future__ import annotations

import math
from typing import Any

import shapely

from cosim.scenario import drivable

DEEP_MARGIN = 0.1
"""More than GEOS's error in a shrinking buffer (arcs as chords, input simplified by 1 % of the distance) [m]."""


class Area:
    """The network's drivable area, its shrunk copies and the per-segment boundaries an AV observes."""

    def __init__(self, net: Any) -> None:
        self.net = net
        self.drivable = drivable(net)
        """Where a footprint is not a wall contact (prepared: ``contains`` runs every step)."""
        shapely.prepare(self.drivable)
        self._inside: dict[float, Any] = {}
        self._bnd_cache: dict[tuple, tuple] = {}

    def deep_inside(self, radius: float) -> Any:
        """The drivable area shrunk by ``radius`` [m] plus DEEP_MARGIN (prepared, cached per radius).

        A vehicle whose footprint fits a circle of ``radius`` around a centre in there cannot touch the edge.
        """
        if radius not in self._inside:
            inner = self.drivable.buffer(-(radius + DEEP_MARGIN))
            shapely.prepare(inner)
            self._inside[radius] = inner
        return self._inside[radius]

    def boundary(self, segment: int, av_id: str = "") -> Any:
        """The lot AV ``av_id`` on ``segment`` sees: the lot itself, or its segment plus the way on.

        On a road the lot is segment i joined with segment i+1 (when their union is one polygon), so the
        exit edge is a passage, not a wall; a junction segment is never its far end: the edge after the
        junction joins too. A junction is as short as its area, and the lot would end a few metres past
        it: the planner's rollouts at road speed then run off the lot's open end, and only a slow approach
        stays on it.
        """
        if self.net.kind == "lot":
            return self.net.boundary
        return self._joined(segment, av_id)[0]

    def ends(self, segment: int, av_id: str = "") -> tuple[tuple[float, float, float], ...]:
        """The open ends of :meth:`boundary` on a road (``Place.ends``): its segment's entry, its far exit."""
        if self.net.kind == "lot":
            return ()
        segs = self.net.segments_of(av_id)
        first, last = segs[min(segment, len(segs) - 1)].entry, self._joined(segment, av_id)[1].exit_pose
        return tuple((float(p.x), float(p.y), float(p.h)) for p in (first, last))

    def junction_ahead(self, segment: int, av_id: str = "") -> float:
        """``Place.junction_ahead``: from ``segment``'s exit to the next junction's entry along the route [m].

        0 on a junction or the segment just before one; the segments in between measured entry to exit
        (their chords); -1 when no junction follows (a lot, a corridor, the route's last junction passed).
        """
        if self.net.kind == "lot":
            return -1.0
        segs = self.net.segments_of(av_id)
        i = min(segment, len(segs) - 1)
        if segs[i].kind == "junction":
            return 0.0
        d = 0.0
        for s in segs[i + 1:]:
            if s.kind == "junction":
                return d
            d += math.hypot(s.exit_pose.x - s.entry.x, s.exit_pose.y - s.entry.y)
        return -1.0

    def _joined(self, segment: int, av_id: str) -> tuple[Any, Any]:
        """The road lot of :meth:`boundary` and the segment whose exit is its far end.

        Segment i, then the segments after it up to the first that is not a junction, while the union
        stays one polygon.
        """
        segs = self.net.segments_of(av_id)
        i = min(segment, len(segs) - 1)
        lot, far = segs[i].polygon, segs[i]
        for nxt in segs[i + 1:]:
            merged = lot.union(nxt.polygon)
            if merged.geom_type != "Polygon":
                break
            lot, far = merged, nxt
            if nxt.kind != "junction":
                break
        return lot, far

    def boundary_tuple(self, segment: int, av_id: str = "") -> tuple:
        """:meth:`boundary`'s exterior vertices, as an observation carries them (cached)."""
        own = av_id if av_id in self.net.av_segments else ""
        key = (own, segment) if self.net.kind == "road" else ("", -1)
        if key not in self._bnd_cache:
            coords = list(self.boundary(segment, own).exterior.coords)[:-1]
            self._bnd_cache[key] = tuple((float(x), float(y)) for x, y in coords)
        return self._bnd_cache[key]
