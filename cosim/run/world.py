"""The world as SUMO leaves it after a step, read once: it serves the step's record and the next observation."""

from __future__ import annotations

from typing import Any

import numpy as np

from cosim import sumo
from cosim.core import dynamics
from cosim.run.goals import Goals
from cosim.run.vehicles import AV
from cosim.sumo import World


class WorldView:
    """Every non-AV vehicle after the last step, which AVs SUMO still has, and who was ever seen."""

    def __init__(self, sim: Any, avs: dict[str, AV], parked_ids: set[str], goals: Goals) -> None:
        self.sim = sim
        self.avs = avs
        self.parked_ids = parked_ids
        self.goals = goals
        self.world = World((), (), np.zeros((0, len(sumo.COLUMNS))))
        """Every non-AV vehicle after the last step (SUMO's view)."""
        self.kinds: list[str] = []
        """``parked`` or ``human``, per row of :attr:`world`."""
        self.t = 0.0
        """SUMO's time [s] when :attr:`world` was read."""
        self.in_sumo: set[str] = set()
        """AV ids SUMO has in its network after the last step."""
        self.humans_seen: set[str] = set()
        """Every human vehicle seen so far (the summary's ``humans``)."""

    def read(self, k: int) -> None:
        """Read SUMO after step ``k``; an AV SUMO drives moves its plant to SUMO's pose; a vanished AV has left."""
        self.t = self.sim.time()
        everyone = self.sim.world()
        others, in_sumo = [], set()
        for i, vid in enumerate(everyone.ids):
            av = self.avs.get(vid)
            if av is None:
                others.append(i)
                continue
            in_sumo.add(vid)
            if av.plant.released:  # an AV driven by SUMO's fallback driver: the plant follows SUMO
                x, y, h, v = everyone.data[i, [sumo.X, sumo.Y, sumo.H, sumo.SPEED]].tolist()
                av.plant.state = np.asarray(dynamics.make_state(x, y, v, h), dtype=float)
        self.world = everyone.take(others)
        self.kinds = ["parked" if vid in self.parked_ids else "human" for vid in self.world.ids]
        for vid in sorted(self.in_sumo - in_sumo):
            self.goals.left_network(self.avs[vid], k, self.sim.time())
        self.in_sumo = in_sumo
        self.humans_seen.update(vid for vid, kind in zip(self.world.ids, self.kinds, strict=True) if kind == "human")

    def remove(self, vid: str) -> bool:
        """Take an AV out of SUMO; False if SUMO no longer has it."""
        if vid not in self.in_sumo:
            return False
        self.sim.remove(vid)
        self.in_sumo.discard(vid)
        return True
