"""Observation building (sumo → bus): what one AV sees of the world after the last step."""

from __future__ import annotations

from typing import Any

import msgspec
import numpy as np

from cosim import sumo
from cosim.core.bus import SCHEMA_VERSION, Observation, Place, Vehicle, VehicleSpec
from cosim.run.area import Area
from cosim.run.goals import Goals
from cosim.run.vehicles import AV
from cosim.run.world import WorldView
from networks.geometry import lot_place, segment_place
from networks.segmenter import lot_view

REACH = 60.0
"""Other vehicles farther than this from an AV are left out of its observation [m]."""


def vehicle_spec(v: Any) -> VehicleSpec:
    """The AVs' parameters as an observation carries them (every AV of a scenario shares them)."""
    return VehicleSpec(v.length, v.width, v.wheelbase, v.max_accel, v.max_steer, v.max_speed, v.max_reverse_speed)


def place_of(net: Any, av: AV) -> Place:
    """The static place around ``av``'s goal: its spot, mouth and aisle (a lot) or its segment and exit edge."""
    if net.kind == "lot":
        return lot_place(net.lot, av.goal_name, av.direction)
    segs = net.segments_of(av.id)
    return segment_place(segs[min(av.segment, len(segs) - 1)])


class Observer:
    """Builds each AV's :class:`Observation`: its state, goal, boundary and the vehicles within REACH."""

    def __init__(self, net: Any, area: Area, goals: Goals, spec: VehicleSpec, run_id: str, dt: float) -> None:
        self.net = net
        self.area = area
        self.goals = goals
        self.spec = spec
        self.run_id = run_id
        self.dt = dt
        self._places: dict[tuple[str, int], Place] = {}

    def build(self, av: AV, k: int, view: WorldView, avs: dict[str, AV]) -> Observation:
        """What ``av`` sees at step ``k``: the world of ``view`` plus the other AVs SUMO has, with their plans."""
        goal, kind = self.goals.pose(av)
        state = av.plant.state
        world, kinds = view.world, view.kinds
        others: list[Vehicle] = []
        if len(world):
            d = world.data
            near = np.flatnonzero(np.hypot(d[:, sumo.X] - state[0], d[:, sumo.Y] - state[1]) < REACH)
            for j, (x, y, h, _, _, length, width, vx, vy) in zip(near.tolist(), d[near].tolist(), strict=True):
                others.append(Vehicle(world.ids[j], kinds[j], x, y, vx, vy, h, length, width))
        for o in avs.values():
            if o.id != av.id and o.id in view.in_sumo:
                p, link = o.plant, o.link
                others.append(Vehicle(o.id, "av", *map(float, p.state), p.params.length, p.params.width,
                                      link.plan, link.plan_t0, link.plan_dt))
        bnd = self.area.boundary_tuple(av.segment, av.id)
        if kind == "exit":
            # the segment as a lot: its "spot" is the free place on the exit edge closest to its middle
            segs = self.net.segments_of(av.id)
            seg = segs[min(av.segment, len(segs) - 1)]
            lv = lot_view(seg, state, others, REACH, av_length=av.plant.params.length,
                          av_width=av.plant.params.width)
            goal = (lv.goal.x, lv.goal.y, lv.goal.h)
        return Observation(
            SCHEMA_VERSION,
            self.run_id,
            k,
            view.t,
            self.dt,
            av.id,
            tuple(state.tolist()),
            goal,
            kind,
            bnd,
            tuple(others),
            self.spec,
            av.segment,
            self._place(av),
        )

    def _place(self, av: AV) -> Place:
        """:func:`place_of` with the boundary's open ends, once per AV and segment (it is static)."""
        key = (av.id, av.segment)
        if key not in self._places:
            place = place_of(self.net, av)
            if self.net.kind != "lot":
                place = msgspec.structs.replace(place, ends=self.area.ends(av.segment, av.id),
                                                junction_ahead=self.area.junction_ahead(av.segment, av.id))
            self._places[key] = place
        return self._places[key]
