"""The controller interface: one observation in, one action out.

A controller runs in its own process (:mod:`controllers.process`) and never touches SUMO. It sees the
AV's state, its goal, the drivable area and the other vehicles, all in the ENU centre frame.
"""

from __future__ import annotations

import functools
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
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


ControllerFactory = Callable[[int], Controller]
_REGISTRY: dict[str, tuple[str, ControllerFactory]] = {}
BUILTIN_MODULES = {
    "reference": "controllers.reference",
    "aif": "controllers.aif",
    "mpc": "controllers.mpc",
    "slow": "controllers.faulty",
    "crash": "controllers.faulty",
}
"""Built-in controller names → the module that registers each; imported only when asked for, so a
process that runs the reference controller never pays for importing torch."""


def register(name: str, summary: str) -> Callable[[ControllerFactory], ControllerFactory]:
    """Register a controller factory ``f(seed) -> Controller`` under ``name``."""

    def deco(factory: ControllerFactory) -> ControllerFactory:
        _REGISTRY[name] = (summary, factory)
        return factory

    return deco


def known_names() -> list[str]:
    """Names ``make_controller`` accepts, without importing any controller module."""
    return sorted(set(BUILTIN_MODULES) | set(_REGISTRY))


def available() -> dict[str, str]:
    """Controller names with their one-line summaries (imports every built-in)."""
    for name in BUILTIN_MODULES:
        _load(name)
    return {k: v[0] for k, v in sorted(_REGISTRY.items())}


def warm_up(ctrl: Controller, decisions: int = 3) -> None:
    """A few dummy decisions in a made-up lot (imports, caches, compiled loops, first numpy/torch calls), then reset.

    The controller process declares its liveliness token after construction, so this cost is paid
    before step 0 instead of in the first step's latency (a first decision that compiles or loads the
    numba loops takes seconds: past the deadline).
    """
    from cosim.core.bus import SCHEMA_VERSION, Vehicle, VehicleSpec

    p = VehicleParams()
    spec = VehicleSpec(p.length, p.width, p.wheelbase, p.max_accel, p.max_steer, p.max_speed, p.max_reverse_speed)
    car = Vehicle("warm", "parked", 7.5, 2.75, 0.0, 0.0, -1.5708, p.length, p.width)
    # another AV with a plan: the loops that read other AVs' plans compile here too, not in a run's first
    # steps (where they once cost three steps of fallback in the first episode of a fresh cache)
    path = tuple((16.0 - 0.2 * i, 14.0, 3.1416 - 0.01 * i) for i in range(10))
    av = Vehicle("warm-av", "av", 16.0, 14.0, -1.0, 0.0, 3.1416, p.length, p.width, path, 0.2, 0.2)
    obs = Observation(SCHEMA_VERSION, "warm-up", 0, 0.0, 0.1, "warm", (10.0, 9.5, 1.0, 0.0, 0.0),
                      (10.5, 2.75, -1.5708), "spot", ((0.0, 0.0), (21.0, 0.0), (21.0, 19.0), (0.0, 19.0)),
                      (car, av), spec)
    ctrl.reset(obs)
    for _ in range(decisions):
        ctrl.act(obs)
    ctrl.reset(obs)


def precompile() -> None:
    """Compile the built-in controllers' numba loops into numba's cache, or load them from it.

    One warmed-up instance of each. ``make install`` and the test session run it, so that controller
    processes started together do not each compile the same loops (seconds each, the first time).
    """
    from controllers.aif import AIFController
    from controllers.mpc import MPPIController

    for ctrl in (AIFController(0), MPPIController(0)):
        warm_up(ctrl)


def make_controller(name: str, seed: int) -> Controller:
    """Instantiate the controller called ``name``; ``KeyError`` naming the known ones otherwise."""
    _load(name)
    if name not in _REGISTRY:
        raise KeyError(f"unknown controller {name!r}; known: {known_names()}")
    return _REGISTRY[name][1](seed)


def _load(name: str) -> None:
    import importlib

    mod = BUILTIN_MODULES.get(name)
    if mod is None or name in _REGISTRY:
        return
    try:
        importlib.import_module(mod)
    except ModuleNotFoundError as e:
        if e.name != mod:  # a real missing dependency inside an existing module
            raise
