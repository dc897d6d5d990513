"""The options of one ``cosim run`` (and of ``cosim replay``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from cosim.core import checks
from cosim.core.bus import BusConfig

RUN_FILES = ("config.json", "summary.json", "trajectories.csv", "events.jsonl", "bus.log")
"""Files that make a folder a run folder (never overwritten without ``--force``)."""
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
    force: bool = False
    """Reuse ``out`` even if it holds an earlier run (its files are replaced)."""
    partial: bool = False
    """Replay: a truncated ``bus.log`` replays its complete steps instead of stopping with an error."""
    plot: bool = True
    """Draw ``trajectories.png`` at the end (a study's thousands of runs may skip it: ``cosim plot`` later)."""
    all_steps: bool = False
    """Run every one of the steps (the time limit) even when every AV is at its goal (fixed-length runs)."""


def check(cfg: RunConfig) -> None:
    """The options a user gives, each against what it must be (UserError naming the flag)."""
    if cfg.seed is not None:
        checks.seed("--seed", cfg.seed)
    if cfg.steps is not None:
        checks.positive_int("--steps", cfg.steps, "steps")
    checks.positive("--deadline-ms", cfg.deadline_ms, "milliseconds")
    checks.positive("connect_timeout_s", cfg.connect_timeout_s, "seconds")
    if cfg.run_id is not None:
        checks.key_chunk("--run-id", cfg.run_id)
    out = Path(cfg.out)
    if "," in str(out.resolve()):  # SUMO reads comma-separated file lists
        raise checks.fail("--out", str(out), "a folder whose path has no ',' (SUMO reads comma-separated lists)")
    checks.new_folder("--out", out, cfg.force, RUN_FILES)
