"""The controller interface: one observation in, one action out (:class:`Controller`, :class:`Action`).

A controller runs in its own process (:mod:`controllers.process`) and never touches SUMO. It sees the
AV's state, its goal, the drivable area and the other vehicles, all in the ENU centre frame.
"""

from __future__ import annotations

import functools
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from cosim.core.bus import Observation
from cosim.core.dynamics import VehicleParams


@dataclass(frozen=True)
class Action:
    """A command: throttle [m/s²] and front wheel angle [rad]."""

    throttle: float
    steer: float
    plan: tuple[tuple[float, float, float], ...] = ()
    """Optional: the intended path, centre poses ``(x, y, h)`` at ``plan_dt``, ``2 plan_dt``, ... after now
    (sent with the command; the other AVs' controllers see it, ``cosim.core.bus.Vehicle.plan``)."""
    plan_dt: float = 0.0


class Controller(ABC):
    """Decides one AV's action each step. Implementations must be deterministic given their seed."""

    name: str = ""

    def reset(self, obs: Observation) -> None:  # noqa: B027 - optional hook, empty by default
        """Called with the first observation of a run (or after a restart); override to initialise."""

    @abstractmethod
    def act(self, obs: Observation) -> Action:
        """The action for step ``obs.step``."""

    def take_events(self) -> list[dict]:
        """Events since the last call (JSON-serialisable dicts); the process sends them with the command."""
        return []


def ego_of(obs: Observation) -> np.ndarray:
    """The AV's state ``[x, y, vx, vy, h]`` from an observation; ``ValueError`` if any of it is not finite."""
    if not all(map(math.isfinite, obs.ego)):
        raise ValueError(f"non-finite ego state {obs.ego}")
    return np.asarray(obs.ego, dtype=float)


def params_of(obs: Observation) -> VehicleParams:
    """The AV's :class:`VehicleParams` from an observation."""
    v = obs.vehicle
    return _params(v.length, v.width, v.wheelbase, v.max_accel, v.max_steer, v.max_speed, v.max_reverse_speed)


@functools.lru_cache(maxsize=64)
def _params(*fields: float) -> VehicleParams:
    """One (immutable) :class:`VehicleParams` per vehicle type: its checks run once, not every decision."""
    return VehicleParams(*fields)


def others_array(obs: Observation) -> np.ndarray:
    """Other vehicles as ``[n, 7]``: x, y, vx, vy, h, length, width."""
    if not obs.others:
        return np.zeros((0, 7))
    return np.array([(o.x, o.y, o.vx, o.vy, o.h, o.length, o.width) for o in obs.others], dtype=float)
