"""Warming a controller up before step 0: a few decisions in made-up lots and on a made-up road."""

from __future__ import annotations

import copy

import msgspec
import numpy as np

from controllers.base import Controller
from cosim.core.bus import SCHEMA_VERSION, Observation, Place, Vehicle, VehicleSpec
from cosim.core.dynamics import VehicleParams
from networks.geometry import lot_place, parking_lot


def warm_up(ctrl: Controller, decisions: int = 3) -> None:
    """A few dummy decisions in made-up places (imports, caches, compiled loops, first numpy/torch calls), then reset.

    The controller process declares its liveliness token after construction, so this cost is paid
    before step 0 instead of in the first step's latency (a first decision that compiles or loads the
    numba loops takes seconds: past the deadline).
    """
    p = VehicleParams()
    spec = VehicleSpec(p.length, p.width, p.wheelbase, p.max_accel, p.max_steer, p.max_speed, p.max_reverse_speed)
    car = Vehicle("warm", "parked", 7.5, 2.75, 0.0, 0.0, -1.5708, p.length, p.width)
    # another AV with a plan: the loops that read other AVs' plans compile here too, not in a run's first steps
    path = tuple((16.0 - 0.2 * i, 14.0, 3.1416 - 0.01 * i) for i in range(10))
    av = Vehicle("warm-av", "av", 16.0, 14.0, -1.0, 0.0, 3.1416, p.length, p.width, path, 0.2, 0.2)
    obs = Observation(SCHEMA_VERSION, "warm-up", 0, 0.0, 0.1, "warm", (10.0, 9.5, 1.0, 0.0, 0.0),
                      (10.5, 2.75, -1.5708), "spot", ((0.0, 0.0), (21.0, 0.0), (21.0, 19.0), (0.0, 19.0)),
                      (car, av), spec, place=lot_place(parking_lot("warm-up", 3), "B1"))
    ctrl.reset(obs)
    for _ in range(decisions):
        ctrl.act(obs)
    ctrl.reset(obs)
    # the loops only other places use: a lot whose boundary is not convex, a road segment (an exit goal with
    # side walls, a car ahead), the same alone. On a shallow copy with a generator of its own, so that the
    # controller's own draws and state are those of the lot's decisions alone
    notched = msgspec.structs.replace(obs, boundary=((0.0, 0.0), (21.0, 0.0), (21.0, 19.0), (5.0, 19.0),
                                                     (5.0, 17.0), (0.0, 17.0)))
    seg = ((0.0, 0.0), (50.0, 0.0), (50.0, -6.0), (0.0, -6.0))
    ahead = Vehicle("warm-car", "human", 25.0, -3.0, 5.0, 0.0, 0.0, p.length, p.width)
    road = Observation(SCHEMA_VERSION, "warm-up", 0, 0.0, 0.1, "warm", (8.0, -3.0, 7.5, 0.0, 0.0), (50.0, -3.0, 0.0),
                       "exit", ((50.0, 0.0), (100.0, 0.0), (100.0, -6.0), (50.0, -6.0), (0.0, -6.0), (0.0, 0.0)),
                       (ahead,), spec, place=Place(seg, ((50.0, -6.0), (50.0, 0.0)), 6.0, seg,
                                   ends=((0.0, -3.0, 0.0), (100.0, -3.0, 0.0))))
    scratch = copy.copy(ctrl)
    if isinstance(getattr(scratch, "rng", None), np.random.Generator):
        scratch.rng = np.random.default_rng(0)
    for o in (notched, road, msgspec.structs.replace(road, others=())):
        scratch.reset(o)
        for _ in range(decisions):
            scratch.act(o)
    ctrl.reset(obs)
