"""Goals and segment hand-over: where each AV is headed, and when it has arrived."""

from __future__ import annotations

import math
from typing import Any

from cosim.core import dynamics
from cosim.run.vehicles import AV
from networks.geometry import goal_errors, parked


class Goals:
    """Each AV's goal pose (its spot, or its segment's exit) and the checks that move it on."""

    def __init__(self, net: Any, rec: Any, dt: float) -> None:
        self.net = net
        self.rec = rec
        self.dt = dt
        self.leaving: list[str] = []
        """AVs past their road's last exit: removed from SUMO once their last step is recorded."""

    def pose(self, av: AV) -> tuple[tuple[float, float, float], str]:
        """The AV's goal pose and kind (``spot`` or ``exit``)."""
        if self.net.kind == "lot":
            s = self.net.lot.spot(av.goal_name)
            return (s.x, s.y, s.h), "spot"
        segs = self.net.segments_of(av.id)
        e = segs[min(av.segment, len(segs) - 1)].exit_pose
        return (e.x, e.y, e.h), "exit"

    def errors(self, av: AV) -> tuple[float, float]:
        """Position [m] and heading [rad] error to the goal pose (a spot the AV's ``direction`` round)."""
        goal, kind = self.pose(av)
        s = av.plant.state
        if kind != "spot":
            return goal_errors(s[0], s[1], s[4], goal, either_way=False)
        return goal_errors(s[0], s[1], s[4], goal, av.direction == "either", av.direction)

    def segments_done(self, av: AV) -> int:
        """Road segments the AV has completed (0 in a lot)."""
        if self.net.kind != "road":
            return 0
        return min(av.segment, len(self.net.segments_of(av.id)))

    def segments_total(self, av: AV) -> int:
        """The segments of the AV's route (0 in a lot)."""
        return len(self.net.segments_of(av.id)) if self.net.kind == "road" else 0

    def check(self, av: AV, k: int, t: float) -> None:
        """After step ``k``: has the AV parked, or crossed its segment's exit (perhaps the road's last)?"""
        s = av.plant.state
        if self.net.kind == "lot":
            pos, dh = self.errors(av)
            if parked(s[0], s[1], s[4], dynamics.speed_one(s), self.pose(av)[0], av.direction):
                self._reached(av, k)
                self.rec.event(
                    "goal_reached",
                    k,
                    t,
                    av=av.id,
                    position_error_m=round(pos, 4),
                    heading_error_deg=round(math.degrees(dh), 3),
                )
            return
        segs = self.net.segments_of(av.id)
        while av.segment < len(segs):
            e = segs[av.segment].exit_pose
            ahead = (s[0] - e.x) * math.cos(e.h) + (s[1] - e.y) * math.sin(e.h)
            if ahead <= 0:
                break
            self.rec.event("segment_completed", k, t, av=av.id, segment=av.segment, kind=segs[av.segment].kind)
            av.segment += 1
        if av.segment >= len(segs):
            self._reached(av, k)
            self.rec.event("goal_reached", k, t, av=av.id)
            # past the road's last exit it leaves, as SUMO's own drivers do at their routes' ends (held
            # there it would be a stopped car at the end of the road), once this step is recorded
            self.leaving.append(av.id)

    def left_network(self, av: AV, k: int, t: float) -> None:
        """SUMO removed an AV (its driver model drove it off the end of its route)."""
        self.rec.event("av_left_network", k, t, av=av.id)
        segs = self.net.segments_of(av.id)
        if self.net.kind == "road" and not av.reached and av.segment >= len(segs) - 1:
            seg = segs[av.segment]
            self.rec.event("segment_completed", k, t, av=av.id, segment=av.segment, kind=seg.kind)
            av.segment = len(segs)
            self._reached(av, k)
            self.rec.event("goal_reached", k, t, av=av.id)

    def _reached(self, av: AV, k: int) -> None:
        av.reached, av.time_to_goal = True, round(k * self.dt, 6)
