"""Junction metrics: per AV and junction segment the time waited and the smallest post-encroachment time.

The conflict area of a junction segment is its polygon cut into square cells (:data:`PET_CELL`); a vehicle
occupies a cell when the cell's centre lies inside its footprint. The post-encroachment time (PET) of a
pair at a cell is the time from the last step the first vehicle occupied it to the first step the second
does (0 when both occupy it at once); the AV's PET at a junction is the smallest over the cells and every
other vehicle (humans, parked cars, other AVs), either one first. Humans' time through a junction is
the time their centre spends inside the segment polygon, grouped by movement (:func:`movement`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import shapely

from cosim import sumo
from cosim.core import frames
from cosim.run.vehicles import AV
from cosim.sumo import World
from networks.geometry import Segment
from networks.vtypes import AV_PARAMS

PET_CELL = 0.5
"""Side of a conflict-area cell [m]: a tenth of a car's length, finer than any footprint's width."""
WAIT_SPEED = 0.5
"""The AV waits while slower than this [m/s] (the speed a parked AV may keep)."""
APPROACH = 2 * AV_PARAMS.length
"""Just before a junction: the AV's centre within this distance of the junction polygon [m] (two cars)."""


def movement(h_in: float, h_out: float) -> str:
    """The movement through a junction from the headings at entry and exit [rad].

    ``<entry direction>-<turn>``: the entry heading to the nearest of E/N/W/S, the turn ``left``/
    ``straight``/``right``/``back`` from the heading change (beyond ±45°, ±135°).
    """
    arm = "ENWS"[round(frames.wrap(h_in) / (math.pi / 2)) % 4]
    dh = math.degrees(frames.wrap(h_out - h_in))
    turn = "straight" if abs(dh) <= 45 else "left" if 45 < dh <= 135 else "right" if -135 <= dh < -45 else "back"
    return f"{arm}-{turn}"


def _occupancy(cells: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``[n, M]``: which of the cell centres ``cells [M, 2]`` lie inside each footprint ``(x, y, h, l, w)``."""
    dx = cells[None, :, 0] - rows[:, 0:1]
    dy = cells[None, :, 1] - rows[:, 1:2]
    c, s = np.cos(rows[:, 2:3]), np.sin(rows[:, 2:3])
    lon, lat = c * dx + s * dy, -s * dx + c * dy
    return (np.abs(lon) <= rows[:, 3:4] / 2) & (np.abs(lat) <= rows[:, 4:5] / 2)


@dataclass
class _AVAtJunction:
    """One AV's accumulators at one junction segment."""

    waited: float = 0.0
    """Time spent slower than WAIT_SPEED inside or just before the junction [s]."""
    pet: float = math.inf
    """Smallest post-encroachment time [s]."""
    pet_with: str | None = None
    """The vehicle of that PET."""
    t_in: float | None = None
    """The first time its centre was inside the polygon [s]."""
    h_in: float = 0.0
    """Its heading then [rad]."""
    through: float | None = None
    """From the first to the last step its centre was inside the polygon, plus one step [s]."""
    move: str | None = None
    """Its movement (:func:`movement`)."""
    last_self: np.ndarray | None = None
    """Per cell, the last time the AV occupied it [s] (-inf: never)."""
    last_other: np.ndarray | None = None
    """Per cell, the last time another vehicle occupied it [s]."""
    other_id: np.ndarray | None = None
    """Per cell, the index into ``ids`` of that vehicle."""
    prev_self: np.ndarray | None = None
    """Per cell, occupied by the AV at the previous step."""
    prev_other: np.ndarray | None = None
    """Per cell, occupied by another vehicle at the previous step."""


@dataclass
class _Junction:
    """One junction segment of the route: its cells and the humans' passages."""

    seg: Segment
    cells: np.ndarray
    """Centres ``[M, 2]`` of the cells inside the polygon [m]."""
    bounds: tuple[float, float, float, float]
    visits: dict = field(default_factory=dict)
    """Human id → [first time inside [s], heading then [rad], last time inside [s], heading then [rad]]."""
    t_last: float = -math.inf
    """The last checked step's time [s]."""


def _junction(seg: Segment) -> _Junction:
    """A junction segment's conflict area: the cell centres inside its polygon."""
    x0, y0, x1, y1 = seg.polygon.bounds
    gx, gy = np.meshgrid(np.arange(x0 + PET_CELL / 2, x1, PET_CELL), np.arange(y0 + PET_CELL / 2, y1, PET_CELL))
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    pts = pts[shapely.contains_xy(seg.polygon, pts[:, 0], pts[:, 1])]
    return _Junction(seg, pts, (x0, y0, x1, y1))


class JunctionMetrics:
    """Per step: the AVs' waits and PETs and the humans' times through the junction segments of the route."""

    def __init__(self, routes: dict[str, tuple[Segment, ...] | list[Segment]]) -> None:
        self.junctions: list[_Junction] = []
        """The junction segments of the AVs' routes, each once (by junction and edges), in driving order."""
        self.ids: list[str] = []
        """Vehicle ids seen in a conflict area (``other_id`` indexes it)."""
        self._index: dict[str, int] = {}
        self.on: dict[str, list[tuple[int, int]]] = {}
        """AV id → (index into :attr:`junctions`, segment index on its route) per junction of its route."""
        keys: dict[tuple, int] = {}
        for av_id, segments in routes.items():
            self.on[av_id] = []
            for seg in segments:
                if seg.kind != "junction":
                    continue
                key = (seg.extra.get("junction"), seg.extra.get("from"), seg.extra.get("to"), seg.polygon.wkb)
                if key not in keys:
                    keys[key] = len(self.junctions)
                    self.junctions.append(_junction(seg))
                self.on[av_id].append((keys[key], seg.index))
        self.at = {a: [_AVAtJunction() for _ in on] for a, on in self.on.items()}
        """AV id → its accumulators per junction of its route."""

    def _id(self, vid: str) -> int:
        if vid not in self._index:
            self._index[vid] = len(self.ids)
            self.ids.append(vid)
        return self._index[vid]

    def check(self, t: float, dt: float, world: World, kinds: list[str], avs: list[AV]) -> None:
        """Step at time ``t`` [s]: ``avs`` are the AVs SUMO has; ``world`` every other vehicle."""
        if not self.junctions:
            return
        av_rows = np.array([(*a.plant.state[[0, 1, 4]].tolist(), a.plant.params.length, a.plant.params.width)
                            for a in avs]).reshape(-1, 5)  # fmt: skip
        w = world.data
        w_rows = w[:, [sumo.X, sumo.Y, sumo.H, sumo.LENGTH, sumo.WIDTH]] if len(world) else np.zeros((0, 5))
        for j, jn in enumerate(self.junctions):
            x0, y0, x1, y1 = jn.bounds
            self._humans(jn, t, world, kinds, w_rows)
            # the vehicles whose bounding circle reaches the polygon's bounding box
            r_w = 0.5 * np.hypot(w_rows[:, 3], w_rows[:, 4])
            near_w = np.flatnonzero((w_rows[:, 0] > x0 - r_w) & (w_rows[:, 0] < x1 + r_w)
                                    & (w_rows[:, 1] > y0 - r_w) & (w_rows[:, 1] < y1 + r_w))  # fmt: skip
            rows = np.concatenate([av_rows, w_rows[near_w]])
            names = [a.id for a in avs] + [world.ids[i] for i in near_w.tolist()]
            occ = _occupancy(jn.cells, rows) if len(rows) else np.zeros((0, len(jn.cells)), dtype=bool)
            for i, av in enumerate(avs):
                for n, (jj, idx) in enumerate(self.on.get(av.id, ())):
                    if jj == j:
                        self._av(self.at[av.id][n], jn, idx, av, t, dt, occ, i, names)

    def _humans(self, jn: _Junction, t: float, world: World, kinds: list[str], w_rows: np.ndarray) -> None:
        jn.t_last = t
        if not len(world):
            return
        for i in np.flatnonzero(shapely.contains_xy(jn.seg.polygon, w_rows[:, 0], w_rows[:, 1])).tolist():
            if kinds[i] == "human":
                h = float(w_rows[i, 2])
                jn.visits.setdefault(world.ids[i], [t, h, t, h])[2:] = [t, h]

    def passages(self, j: int, dt: float) -> list[tuple[str, str, float]]:
        """Junction ``j``'s humans that crossed it: (id, movement, time through [s]), in order of entry.

        The time through runs from the first step the centre is inside the polygon to the last, plus one
        step (a concave polygon may be left and re-entered); one still inside at the last step is left out.
        """
        jn = self.junctions[j]
        return [(vid, movement(v[1], v[3]), round(v[2] - v[0] + dt, 6))
                for vid, v in sorted(jn.visits.items(), key=lambda kv: (kv[1][0], kv[0])) if v[2] < jn.t_last]

    def _av(self, acc: _AVAtJunction, jn: _Junction, idx: int, av: AV, t: float, dt: float, occ: np.ndarray,
            i: int, names: list[str]) -> None:
        s = av.plant.state
        x, y, h = float(s[0]), float(s[1]), float(s[4])
        centre_in = bool(shapely.contains_xy(jn.seg.polygon, x, y))
        # waiting: slow in the junction segment, or in the one before and close to the polygon
        near = av.segment == idx or (av.segment == idx - 1 and jn.seg.polygon.distance(shapely.Point(x, y)) < APPROACH)
        if near and not av.reached and float(np.hypot(s[2], s[3])) < WAIT_SPEED:
            acc.waited += dt
        if centre_in:  # first to last step inside, as the humans' (:meth:`passages`)
            if acc.t_in is None:
                acc.t_in, acc.h_in = t, h
            acc.through, acc.move = round(t - acc.t_in + dt, 6), movement(acc.h_in, h)
        if acc.last_self is None:
            m = len(jn.cells)
            acc.last_self, acc.last_other = np.full(m, -math.inf), np.full(m, -math.inf)
            acc.other_id = np.full(m, -1)
            acc.prev_self, acc.prev_other = np.zeros(m, bool), np.zeros(m, bool)
        mine = occ[i]
        others = np.delete(occ, i, axis=0)
        theirs = others.any(axis=0) if len(others) else np.zeros(len(jn.cells), bool)
        if not mine.any() and not theirs.any() and not acc.prev_self.any():
            acc.prev_other = theirs
            return
        acc.last_self[mine] = t
        if theirs.any():
            cells = np.flatnonzero(theirs)
            first = np.argmax(others[:, cells], axis=0)  # one occupant per cell (the first listed)
            other_names = [n for k, n in enumerate(names) if k != i]
            acc.last_other[cells] = t
            acc.other_id[cells] = [self._id(other_names[f]) for f in first.tolist()]
        # the AV enters cells another vehicle occupied before (or now); another enters cells the AV did
        for entering, last in ((mine & ~acc.prev_self, acc.last_other), (theirs & ~acc.prev_other, acc.last_self)):
            cells = np.flatnonzero(entering & np.isfinite(last))
            if not len(cells):
                continue
            gaps = t - last[cells]
            k = int(np.argmin(gaps))
            if gaps[k] < acc.pet - 1e-12:
                acc.pet = round(float(gaps[k]), 6)
                acc.pet_with = self.ids[int(acc.other_id[cells[k]])]
        acc.prev_self, acc.prev_other = mine, theirs

    def human_times(self, j: int, dt: float) -> dict[str, list[float]]:
        """Junction ``j``'s humans' times through it [s] by movement."""
        out: dict[str, list[float]] = {}
        for _, move, through in self.passages(j, dt):
            out.setdefault(move, []).append(through)
        return out

    def av_entries(self, av_id: str, dt: float) -> list[dict]:
        """The AV's ``junctions`` list of summary.json (step length ``dt`` [s])."""
        out = []
        for (j, idx), acc in zip(self.on.get(av_id, []), self.at.get(av_id, []), strict=True):
            jn = self.junctions[j]
            same = self.human_times(j, dt).get(acc.move, []) if acc.move else []
            out.append({
                "segment": idx,
                "junction": jn.seg.extra.get("junction"),
                "from": jn.seg.extra.get("from"),
                "to": jn.seg.extra.get("to"),
                "waited_s": round(acc.waited, 6),
                "min_pet_s": None if math.isinf(acc.pet) else acc.pet,
                "pet_with": acc.pet_with,
                "time_through_s": acc.through,
                "movement": acc.move,
                "human_median_time_s": round(float(np.median(same)), 4) if same else None,
                "humans_same_movement": len(same),
            })
        return out

    def totals(self, dt: float) -> list[dict]:
        """The top-level ``junctions`` list of summary.json: the humans' passages per junction segment."""
        out = []
        for j, jn in enumerate(self.junctions):
            times = [p[2] for p in self.passages(j, dt)]
            out.append({
                "segment": jn.seg.index,
                "junction": jn.seg.extra.get("junction"),
                "from": jn.seg.extra.get("from"),
                "to": jn.seg.extra.get("to"),
                "humans_through": len(times),
                "human_time_mean_s": round(float(np.mean(times)), 4) if times else None,
                "human_time_median_s": round(float(np.median(times)), 4) if times else None,
                "human_time_by_movement_s": {
                    m: round(float(np.median(v)), 4) for m, v in sorted(self.human_times(j, dt).items())
                },
            })
        return out
