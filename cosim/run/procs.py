"""Controller processes: their command lines and seeds, spawning them, waiting until they are ready, stopping them."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from cosim.core.bus import BusConfig
from cosim.core.errors import FatalError


def controller_seed(run_seed: int, index: int) -> int:
    """Seed of the controller process of the scenario's ``index``-th AV in a run seeded ``run_seed``."""
    return run_seed * 1000 + index


@dataclass(frozen=True)
class Controllers:
    """How the run's controller processes are started."""

    run_id: str
    """Bus run id they join."""
    controller: str
    """Registered controller name."""
    seed: int
    """The run's seed (each AV's controller gets :func:`controller_seed`)."""
    av_ids: tuple[str, ...]
    """The scenario's AVs, in order."""
    bus: BusConfig
    """The simulator's bus settings (``config_file`` is passed on)."""
    endpoints: tuple[str, ...]
    """Where the controllers connect."""
    tokens: dict
    """Per-AV authority tokens (empty: no authority check)."""

    def argv(self, av: str) -> list[str]:
        """The command that starts the controller of ``av``."""
        argv = ["cosim", "controller", "--run", self.run_id, "--av", av, "--controller", self.controller,
                "--seed", str(controller_seed(self.seed, self.av_ids.index(av)))]
        for e in self.endpoints:
            argv += ["--connect", e]
        if self.bus.config_file:
            argv += ["--config", str(self.bus.config_file)]
        return argv

    def print_commands(self) -> None:
        """``--external``: print how to start each controller."""
        print(f"cosim: waiting for {len(self.av_ids)} controller(s) of run {self.run_id}; start them with:",
              flush=True)
        for av in self.av_ids:
            token = f"COSIM_TOKEN={self.tokens[av]} " if self.tokens else ""
            print("  " + token + " ".join(self.argv(av)), flush=True)

    def spawn(self, out: Path) -> dict[str, subprocess.Popen]:
        """One process per AV, its output in ``out/controller-<av>.log``; the token by environment."""
        procs = {}
        for av in self.av_ids:
            argv = [sys.executable, "-m", "cosim", *self.argv(av)[1:]]
            log = open(out / f"controller-{av}.log", "w", encoding="utf-8")
            procs[av] = subprocess.Popen(
                argv,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                # the token goes by environment, not argv: other local users can read argv in ps
                env={**os.environ, "PYTHONUNBUFFERED": "1", "COSIM_TOKEN": self.tokens.get(av, "")},
            )
            log.close()
        return procs


def wait_ready(alive: set[str], avs: list[str], procs: list[subprocess.Popen], timeout: float, out: Path) -> None:
    """Wait until every AV's controller is in ``alive``; FatalError if one exits first or time runs out."""
    t0 = time.monotonic()
    while not all(av in alive for av in avs):
        dead = [p for p in procs if p.poll() is not None]
        if dead:
            raise FatalError(
                f"controller process {dead[0].pid} exited with {dead[0].returncode} before it was "
                f"ready; see {out}/controller-*.log"
            )
        if time.monotonic() - t0 > timeout:
            raise FatalError(f"controllers not ready after {timeout:.0f} s: missing {sorted(set(avs) - alive)}")
        time.sleep(0.01)


def stop(procs: list[subprocess.Popen]) -> None:
    """Controllers exit when the simulator's token goes; terminate the ones that linger."""
    deadline = time.monotonic() + 5.0
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.terminate()
            try:
                p.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                p.kill()
