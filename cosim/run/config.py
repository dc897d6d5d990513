"""The options of one ``cosim run`` (and of ``cosim replay``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from cosim.core.bus import BusConfig

SUMO_DRIVER = "sumo"
"""Controller name for baseline runs where SUMO's own driver model drives the AVs (no bus, no processes)."""


@dataclass(frozen=True)
class RunConfig:
    """Options of one ``cosim run``."""

    scenario: str
    """Built-in scenario name or path of a TOML file."""
    out: Path
    """Run folder."""
    controller: str = "aif"
    """Controller every AV gets (``cosim run --help`` lists them)."""
    seed: int | None = None
    """Overrides the scenario's seed."""
    steps: int | None = None
    """Overrides the scenario's time limit [steps]."""
    external: bool = False
    """Don't spawn controllers: print their commands and wait for them."""
    gui: bool = False
    """TraCI + sumo-gui instead of libsumo."""
    deadline_ms: float = 250.0
    """How long to wait for a step's commands after publishing its observations [ms]."""
    bus: BusConfig = field(default_factory=BusConfig)
    """Where the simulator's zenoh session listens or connects."""
    connect_timeout_s: float = 120.0
    """How long to wait for all controllers to announce themselves [s] (``--external``: 10x)."""
    run_id: str | None = None
    """Bus run id; random when None (it never influences the trajectories)."""
    authority: bool = True
    """Hand each AV's controller a secret token and reject commands without it."""
    fallback: Literal["brake", "sumo"] = "brake"
    """A missing command: brake to a stop, or hand the AV to SUMO's own driver model until commands return."""
    replay_from: Path | None = None
    """Re-run a recorded run folder from its ``bus.log`` commands: no bus, no controllers."""
