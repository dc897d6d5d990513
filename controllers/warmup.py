"""Warming a controller up before step 0: a few decisions in a made-up lot."""

from __future__ import annotations

from controllers.base import Controller
from cosim.core.bus import SCHEMA_VERSION, Observation, Vehicle, VehicleSpec
from cosim.core.dynamics import VehicleParams
from networks.geometry import lot_place, parking_lot


def warm_up(ctrl: Controller, decisions: int = 3) -> None:
    """A few dummy decisions in a made-up lot (imports, caches, compiled loops, first numpy/torch calls), then reset.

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
