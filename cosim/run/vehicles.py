"""One AV as the simulator keeps it: its plant, its goal progress, its metric accumulators, its bus state."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cosim.core import dynamics


@dataclass
class Plant:
    """The AV's bicycle model: what moves it."""

    state: np.ndarray
    """``[x, y, vx, vy, h]`` in the ENU centre frame [m, m, m/s, m/s, rad]."""
    params: dynamics.VehicleParams
    """Its physical parameters."""
    released: bool = False
    """True while SUMO's own driver model drives the AV (``--fallback sumo``); the plant follows SUMO."""


@dataclass
class Tally:
    """The AV's metric accumulators, read by the summary."""

    collisions: int = 0
    """Contacts counted at onset per other vehicle (or the boundary)."""
    min_clearance: float = math.inf
    """Smallest footprint distance to another vehicle so far [m]."""
    contacts: set = field(default_factory=set)
    """What the AV touches at the last checked step."""
    fallback_steps: int = 0
    """Steps without a usable command."""
    decision_ms: list = field(default_factory=list)
    """``compute_ms`` of every applied command [ms]."""
    speeds: list = field(default_factory=list)
    """The AV's speed [m/s] at every step it was driving (not yet at its goal)."""
    human_speeds: list = field(default_factory=list)
    """Speeds [m/s] of human vehicles on the same stretch (same direction, within reach) at those steps."""
    min_ttc: float = math.inf
    """Smallest time to collision with a vehicle ahead or behind in its corridor [s]."""
    min_lateral: float = math.inf
    """Smallest side gap to a vehicle alongside [m]."""
    hard_brakers: set = field(default_factory=set)
    """Human vehicles that braked hard behind the AV."""
    braking_now: set = field(default_factory=set)
    """Those braking hard behind it at the last checked step."""


@dataclass
class Link:
    """The AV's bus state: its controller and the plan it last sent."""

    pid: int | None = None
    """Its controller process (None: external, replayed or SUMO-driven)."""
    plan: tuple = ()
    """The intended path its controller last sent (``Command.plan``), passed on to the other AVs."""
    plan_t0: float = 0.0
    """Sim time of the plan's first pose [s]."""
    plan_dt: float = 0.0
    """Time between the plan's poses [s]."""


@dataclass
class AV:
    """One AV: its id, goal progress and the three records above."""

    id: str
    """Its vehicle id (in SUMO and on the bus)."""
    goal_name: str
    """A spot id, or ``exit``."""
    plant: Plant
    """What moves it."""
    tally: Tally = field(default_factory=Tally)
    """What the summary reports about it."""
    link: Link = field(default_factory=Link)
    """Its controller's side."""
    segment: int = 0
    """The road segment it drives (0 in a lot)."""
    reached: bool = False
    """At its goal (a road: past the last segment's exit)."""
    time_to_goal: float | None = None
    """Sim time it reached its goal [s]."""
    direction: str = "either"
    """Which way round it ends in its spot: ``either``, ``forward`` (nose-in), ``reverse`` (tail-in)."""

    @classmethod
    def at(cls, vid: str, goal: str, state: np.ndarray, params: dynamics.VehicleParams,
           direction: str = "either") -> AV:
        """A fresh AV at ``state``."""
        return cls(vid, goal, Plant(np.asarray(state, dtype=float), params), direction=direction)
