"""Per-step checks of the recorded world: footprint collisions and clearances, traffic metrics, demand backlog."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import shapely

from cosim import sumo
from cosim.core import dynamics
from cosim.run.area import Area
from cosim.run.vehicles import AV
from cosim.sumo import World
from networks.geometry import footprints, vehicle_polygon

CLEARANCE_REACH = 20.0
"""Footprint clearances are computed exactly for vehicles whose centres are this close [m]."""
TRAFFIC_REACH = 50.0
"""Traffic metrics look at vehicles this close to the AV [m]."""
SAME_DIRECTION = math.cos(math.radians(45))
"""Another vehicle drives the AV's way when the cosine of their heading difference exceeds this (45°)."""
HARD_BRAKE = -4.0
"""A human braking harder than this [m/s²] behind the AV counts as a hard brake the AV caused."""


class Collisions:
    """AV footprints against every other footprint nearby and against the drivable area's edge."""

    def __init__(self, area: Area, rec: Any) -> None:
        self.area = area
        self.rec = rec
        self.sumo_collisions = 0
        """SUMO's own collisions involving an AV."""

    def check(self, k: int, t: float, world: World, avs: list[AV]) -> None:
        """Step ``k``: update each AV's contacts and minimum clearance; log each new contact as ``collision``.

        ``avs`` are the AVs SUMO has (one that left the network hits nothing).
        """
        if not avs:
            return
        # footprints (x, y, h, length, width) and their bounding circles: two footprints are at least
        # (centre distance - both radii) apart
        states = [a.plant.state.tolist() for a in avs]
        av_rows = [(s[0], s[1], s[4], a.plant.params.length, a.plant.params.width)
                   for a, s in zip(avs, states, strict=True)]
        av_radius = [0.5 * math.hypot(r[3], r[4]) for r in av_rows]
        w = world.data
        w_radius = 0.5 * np.hypot(w[:, sumo.LENGTH], w[:, sumo.WIDTH])
        for i, av in enumerate(avs):
            tally = av.tally
            x, y, h, length, width = av_rows[i]
            # exact footprint distances for the other AVs and the vehicles within CLEARANCE_REACH, but only
            # where the bounding circles come closer than the AV's clearance so far: the others can neither
            # touch it nor lower its minimum clearance
            reach = tally.min_clearance + av_radius[i] + 1e-6
            near = []
            if len(world):
                dist = np.hypot(w[:, sumo.X] - x, w[:, sumo.Y] - y)
                near = np.flatnonzero((dist < CLEARANCE_REACH) & (dist - w_radius < reach)).tolist()
            near_avs = [
                j for j, r in enumerate(av_rows) if j != i and math.hypot(r[0] - x, r[1] - y) - av_radius[j] < reach
            ]
            fp = vehicle_polygon(x, y, h, length, width) if near or near_avs else None
            contacts = set()
            if near or near_avs:
                cols = [sumo.X, sumo.Y, sumo.H, sumo.LENGTH, sumo.WIDTH]
                others = np.concatenate([w[near][:, cols], np.array([av_rows[j] for j in near_avs]).reshape(-1, 5)])
                d = shapely.distance(fp, footprints(*others.T))
                tally.min_clearance = min(tally.min_clearance, float(d.min()))
                ids = [world.ids[j] for j in near] + [avs[j].id for j in near_avs]
                contacts.update(ids[j] for j in np.flatnonzero(d <= 0.0).tolist())
            # the boundary: a centre deep inside the drivable area (by more than the bounding circle) is inside
            if not av.reached and not shapely.contains_xy(self.area.deep_inside(av_radius[i]), x, y):
                fp = vehicle_polygon(x, y, h, length, width) if fp is None else fp
                if not self.area.drivable.contains(fp):
                    contacts.add("boundary")
            for c in sorted(contacts - tally.contacts):
                tally.collisions += 1
                self.rec.event("collision", k, t, av=av.id, other=c)
            tally.contacts = contacts

    def check_sumo(self, k: int, t: float, reported: list[Any], av_ids: Any) -> None:
        """Count and log SUMO's own collisions that involve an AV (``sumo_collision``)."""
        for c in reported:
            if c.collider in av_ids or c.victim in av_ids:
                self.sumo_collisions += 1
                self.rec.event("sumo_collision", k, t, collider=c.collider, victim=c.victim, type=c.kind)


def traffic(rec: Any, k: int, t: float, world: World, kinds: list[str], avs: list[AV]) -> None:
    """Per driving AV: speed vs humans on the same stretch, time to collision, lateral clearance, hard brakes."""
    for av in avs:
        if av.reached:
            continue
        tally = av.tally
        x, y, _, _, h = av.plant.state.tolist()
        v_av = dynamics.speed_one(av.plant.state)
        tally.speeds.append(abs(v_av))
        if not len(world):
            continue
        # every metric looks at the vehicles within TRAFFIC_REACH only: a handful, one by one
        near = np.flatnonzero(np.hypot(world.data[:, sumo.X] - x, world.data[:, sumo.Y] - y) < TRAFFIC_REACH)
        c, s = math.cos(h), math.sin(h)
        braking = set()
        for j, (wx, wy, wh, v, accel, length, width) in zip(
            near.tolist(), world.data[near, : sumo.VX].tolist(), strict=True
        ):
            human = kinds[j] == "human"
            dx, dy = wx - x, wy - y
            lon, lat = c * dx + s * dy, -s * dx + c * dy
            same_dir = math.cos(wh - h) > SAME_DIRECTION
            if same_dir and human:  # on the same stretch
                tally.human_speeds.append(v)
            # along the AV's axis: gaps ahead/behind in its corridor, and closing speeds
            half_l = (av.plant.params.length + length) / 2
            half_w = (av.plant.params.width + width) / 2
            v_lon = v * math.cos(wh - h)
            corridor = abs(lat) < half_w
            gap = abs(lon) - half_l
            closing = v_av - v_lon if lon > 0 else v_lon - v_av
            if corridor and gap > 0 and closing > 1e-3:
                tally.min_ttc = min(tally.min_ttc, gap / closing)
            if abs(lon) < half_l:  # beside
                tally.min_lateral = min(tally.min_lateral, max(abs(lat) - half_w, 0.0))
            if corridor and lon < 0 and same_dir and human and accel < HARD_BRAKE:  # braking behind
                braking.add(world.ids[j])
        for vid in sorted(braking - tally.braking_now):
            tally.hard_brakers.add(vid)
            rec.event("human_hard_brake", k, t, av=av.id, human=vid)
        tally.braking_now = braking


class Backlog:
    """Demand SUMO cannot insert as given: one ``demand_backlog`` event per flow."""

    def __init__(self, rec: Any, warn: Callable[[str], None]) -> None:
        self.rec = rec
        self.warn = warn
        """Tells the user (the terminal), once per flow."""
        self.flows: set[str] = set()
        """Flows already reported."""

    def check(self, k: int, t: float, pending_ids: list[str]) -> None:
        """Report every flow with at least BACKLOG_WARN vehicles waiting for insertion."""
        from networks.demand import BACKLOG_WARN, backlog_by_flow

        for flow, n in backlog_by_flow(pending_ids).items():
            if n >= BACKLOG_WARN and flow not in self.flows:
                self.flows.add(flow)
                self.rec.event(
                    "demand_backlog", k, t, flow=flow, pending=n,
                    warning="SUMO cannot insert this flow's demand as given",
                )
                self.warn(f"flow {flow}: SUMO cannot insert its demand as given ({n} vehicles waiting at "
                          f"t = {t:g} s; demand_backlog in events.jsonl)")


class Timings:
    """Per-step wall times of the lockstep [ms]."""

    def __init__(self) -> None:
        self.step_ms: list[float] = []
        """The whole step."""
        self.sumo_ms: list[float] = []
        """SUMO's own step inside it."""
        self.overhead_ms: list[float] = []
        """The step minus SUMO's step minus the slowest controller's compute."""
