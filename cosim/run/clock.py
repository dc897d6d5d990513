"""The clock: one lockstep step after another, each as three blocks.

1. **sumo → bus**: from the world SUMO left after step k-1, build each driving AV's observation, publish
   it (to the command source) and log it to ``bus.log``; then record step k-1 (:meth:`Clock.flush`) while
   the controllers decide.
2. **bus → plant**: the command source's step-k commands; an AV without one gets the fallback (brake, or
   SUMO's driver), logged as an event.
3. **plant → sumo**: advance every AV's bicycle model, place it in SUMO with its speed (so human drivers
   react), step SUMO, read the world once, check goals and segment hand-overs.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from cosim.core import bus as busmod
from cosim.core import dynamics
from cosim.core.bus import Command
from cosim.run.commands import CommandSource
from cosim.run.goals import Goals
from cosim.run.junction import JunctionMetrics
from cosim.run.metrics import Backlog, Collisions, Timings, traffic
from cosim.run.observe import Observer
from cosim.run.plant import Plant as MismatchedPlant
from cosim.run.signals import INTERRUPTS
from cosim.run.vehicles import AV
from cosim.run.world import WorldView
from cosim.sumo import World

_ROW = "%d,%.6f,%s,%s,%.6f,%.6f,%.6f,%.6f,%.6f,%.6f\n"
"""One trajectories.csv row: fixed decimals so equal runs are byte-identical."""
BACKLOG_EVERY = 50
"""Every this many steps, check for demand SUMO could not insert [steps]."""


def _parse_event(text: str) -> object:
    """A controller's event as JSON, or the raw text if it is not JSON (never trusted, never fatal)."""
    try:
        return json.loads(text)
    except ValueError:
        return text[:1000]


@dataclass
class Plan:
    """What the plant does for one AV at one step."""

    action: tuple[float, float]
    """Throttle [m/s²] and steer [rad]."""
    sumo_drives: bool = False
    """SUMO's own driver model moves it instead of the plant's pose."""


class Clock:
    """The lockstep loop over the collaborators a run is set up with."""

    def __init__(self, *, sim: Any, rec: Any, source: CommandSource, avs: dict[str, AV], view: WorldView,
                 observer: Observer, goals: Goals, collisions: Collisions, backlog: Backlog, rng: np.random.Generator,
                 noise: np.ndarray, dt: float, fallback: str,
                 mismatch: dict[str, MismatchedPlant] | None = None,
                 junctions: JunctionMetrics | None = None) -> None:
        self.sim = sim
        self.rec = rec
        self.source = source
        self.avs = avs
        self.view = view
        self.observer = observer
        self.goals = goals
        self.collisions = collisions
        self.backlog = backlog
        self.rng = rng
        self.noise = noise
        self.noisy = bool(noise.any())
        self.dt = dt
        self.fallback = fallback
        self.mismatch = mismatch or {}
        """The plants of the AVs with a plant mismatch (:mod:`cosim.run.plant`); the others step the kernel."""
        self.junctions = junctions
        """Waits, PETs and humans' times at the route's junction segments (None: no junction metrics)."""
        self.timings = Timings()
        self.fallbacks: dict[str, int] = {}
        """Fallback AV-steps by reason."""
        self.driven = 0
        """AV-steps with an AV not yet at its goal (the base of the deadline-miss rate)."""
        self.k = 0
        """The step about to run."""
        self.recorded = 0
        """The last step whose rows are in trajectories.csv (``summary.json``'s ``steps``)."""
        self.pending: tuple[int, float, World, list[str]] | None = None
        """Step k's bookkeeping (record, collisions, metrics), done during step k+1's wait for commands."""

    def tick(self) -> None:
        """One lockstep step."""
        t0 = time.perf_counter()
        active = [av for av in self.avs.values() if not av.reached]
        self.driven += len(active)
        # sumo → bus: the world as SUMO left it after the previous step
        t_pub = time.perf_counter()
        for av in active:
            data = busmod.encode(self.observer.build(av, self.k, self.view, self.avs))
            self.source.publish(self.k, av.id, data)
            self.rec.message("obs", self.k, av.id, data)
        self.flush()  # the previous step's bookkeeping runs while the controllers decide
        # bus → plant
        cmds = self.source.collect(self.k, [av.id for av in active], t_pub)
        self.rec.step_done(self.k)
        plans = self._plans(cmds)
        # plant → sumo
        self._advance(plans)
        t_sumo = time.perf_counter()
        self.sim.step()
        self.timings.sumo_ms.append((time.perf_counter() - t_sumo) * 1e3)
        self.k += 1
        self.view.read(self.k)
        for av in self.avs.values():  # goals and segments now: the next observation depends on them
            if not av.reached:
                self.goals.check(av, self.k, self.view.t)
        self.pending = (self.k, self.view.t, self.view.world, self.view.kinds)
        step_ms = (time.perf_counter() - t0) * 1e3
        self.timings.step_ms.append(step_ms)
        # what the lockstep costs beyond SUMO's step and the slowest controller's own compute
        compute = max((c.compute_ms for c in cmds.values()), default=0.0)
        self.timings.overhead_ms.append(step_ms - self.timings.sumo_ms[-1] - compute)

    def _plans(self, cmds: dict[str, Command]) -> list[Plan]:
        """Each AV's action this step: its command, or braking (at its goal, or the fallback)."""
        t_now = self.view.t
        plans = []
        for av in self.avs.values():
            cmd = cmds.get(av.id)
            if cmd is not None and cmd.events:
                for e in cmd.events:
                    self.rec.event("controller_event", self.k, t_now, av=av.id, detail=_parse_event(e))
            if cmd is not None and not av.reached:
                plans.append(Plan((cmd.throttle, cmd.steer)))
                av.tally.decision_ms.append(cmd.compute_ms)
                av.link.plan, av.link.plan_t0, av.link.plan_dt = cmd.plan, cmd.t + cmd.plan_dt, cmd.plan_dt
                continue
            av.link.plan = ()  # braking (fallback or at its goal): the last plan no longer holds
            plan = Plan(dynamics.braking_action(av.plant.state, av.plant.params, self.dt))
            plans.append(plan)
            if av.reached:
                continue
            reason = self.source.missing(av.id)
            if reason is None:  # baseline runs: SUMO's own driver model in the AV's place
                plan.sumo_drives = True
                continue
            av.tally.fallback_steps += 1
            self.fallbacks[reason] = self.fallbacks.get(reason, 0) + 1
            self.rec.event("fallback", self.k, t_now, av=av.id, reason=reason, mode=self.fallback)
            plan.sumo_drives = self.fallback == "sumo"
        return plans

    def _advance(self, plans: list[Plan]) -> None:
        """One bicycle-model step per AV SUMO has; its new pose to SUMO, or the AV to SUMO's driver."""
        avs = list(self.avs.values())
        # one noise draw for all AVs, as a batched step takes it; then the scalar step per AV (a handful)
        noise = self.rng.normal(0.0, self.noise, size=(len(avs), 5)) if self.noisy else [None] * len(avs)
        for i, av in enumerate(avs):
            if av.id not in self.view.in_sumo:  # SUMO removed it: its own driver took it to the route's end
                continue
            p = av.plant
            m = self.mismatch.get(av.id)
            step = dynamics.step_one if m is None else m.step
            state = step(p.state, plans[i].action, p.params, self.dt, noise[i])
            p.state = np.array(state)
            if plans[i].sumo_drives:
                if not p.released:  # SUMO's own driver model takes the AV until commands come back
                    self.sim.release(av.id)
                    p.released = True
                continue
            if p.released:
                self.sim.resume(av.id)
                p.released = False
            self.sim.place(av.id, state[0], state[1], state[4], dynamics.speed_one(state), p.params.length)

    def flush(self) -> None:
        """Step k's bookkeeping, deferred into step k+1's wait.

        Its rows, traffic metrics, collisions, the AVs that leave after it, and (every BACKLOG_EVERY steps)
        the demand backlog.
        """
        if self.pending is None:
            return
        k, t, world, kinds = self.pending
        with INTERRUPTS.held():  # the step's rows on disk and the count of recorded steps go together
            self.pending = None
            self._record(k, t, world, kinds)
            self.recorded = k
        traffic(self.rec, k, t, world, kinds, list(self.avs.values()))
        self.collisions.check(k, t, world, [a for a in self.avs.values() if a.id in self.view.in_sumo])
        self.collisions.check_sumo(k, t, self.sim.collisions(), self.avs)
        if self.junctions is not None:
            self.junctions.check(t, self.dt, world, kinds, [a for a in self.avs.values() if a.id in self.view.in_sumo])
        self._remove_leaving(k, t)
        if k % BACKLOG_EVERY == 0:
            self.backlog.check(k, self.sim.time(), self.sim.pending_ids())

    def _record(self, k: int, t: float, world: World, kinds: list[str]) -> None:
        """Step ``k``'s trajectories.csv rows: the AVs SUMO has, then every other vehicle."""
        rows = [
            _ROW % (k, t, av.id, "av", *av.plant.state.tolist(), dynamics.speed_one(av.plant.state))
            for av in self.avs.values()
            if av.id in self.view.in_sumo
        ]
        # a row of the world is sumo.COLUMNS: x, y, h, speed, accel, length, width, vx, vy
        for vid, kind, (x, y, h, v, _, _, _, vx, vy) in zip(world.ids, kinds, world.data.tolist(), strict=True):
            rows.append(_ROW % (k, t, vid, kind, x, y, vx, vy, h, v))
        self.rec.step_text("".join(rows))

    def _remove_leaving(self, k: int, t: float) -> None:
        """AVs past their road's last exit leave SUMO once their last step is recorded."""
        for vid in self.goals.leaving:
            if self.view.remove(vid):
                self.rec.event("av_left_network", k, t, av=vid)
        self.goals.leaving.clear()

    def loop(self, steps: int, procs: list[Any], all_steps: bool = False) -> None:
        """Tick until ``steps`` or (unless ``all_steps``) every AV is at its goal; log controllers that exit."""
        exited: set[int] = set()
        while self.k < steps and (all_steps or not all(a.reached for a in self.avs.values())):
            self.tick()
            for p in procs:
                if p.pid not in exited and p.poll() is not None:
                    exited.add(p.pid)
                    self.rec.event("controller_exit", self.k, self.sim.time(), pid=p.pid, returncode=p.returncode)
