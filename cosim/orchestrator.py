"""The orchestrator: owns the lockstep loop, the AV plants and the id maps.

One step ``k`` of :meth:`Run.tick` reads as these blocks:

1. **sumo → bus**: from the world SUMO left after step k-1, build each AV's observation (goal: its spot,
   or the free place on its segment's exit), publish obs_k, and log it to ``bus.log``.
2. **deferred bookkeeping**: record step k-1 and check its collisions and traffic metrics while the
   controllers decide.
3. **bus → plant**: wait for cmd_k of every AV whose controller is alive, up to the deadline; a late or
   missing command gets the fallback (brake, or SUMO's driver), logged as an event; commands for any other
   step are dropped, invalid ones rejected, both counted.
4. **plant → sumo**: advance every AV's bicycle model (the one-vehicle fast path), place each in SUMO with
   ``moveToXY(keepRoute=2)`` plus its speed (so human drivers react), step SUMO, read the world once,
   check goals and segment hand-overs.
"""

from __future__ import annotations

import hmac
import json
import math
import os
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import shapely

import networks
from cosim import sumo
from cosim.core import bus as busmod
from cosim.core import dynamics
from cosim.core.bus import SCHEMA_VERSION, BusConfig, Command, Observation, Vehicle, VehicleSpec
from cosim.core.errors import BadMessage, FatalError, UserError
from cosim.recorder import Recorder, plot_trajectories
from cosim.scenario import Scenario
from cosim.scenario import load as load_scenario
from cosim.sumo import Sumo, World
from cosim.sumo import start as start_sumo
from networks.demand import flow_problem
from networks.geometry import footprints, goal_errors, parked, vehicle_polygon
from networks.segmenter import lot_view

_ROW = "%d,%.6f,%s,%s,%.6f,%.6f,%.6f,%.6f,%.6f,%.6f\n"
"""One trajectories.csv row: fixed decimals so equal runs are byte-identical."""
REACH = 60.0
"""Other vehicles farther than this from an AV are left out of its observation [m]."""
SUMO_DRIVER = "sumo"
"""Controller name for baseline runs where SUMO's own driver model drives the AVs (no bus, no processes)."""
DEEP_MARGIN = 0.1
"""More than GEOS's error in a shrinking buffer (arcs as chords, input simplified by 1 % of the distance) [m]."""
CLEARANCE_REACH = 20.0
"""Footprint clearances are computed exactly for vehicles whose centres are this close [m]."""
TRAFFIC_REACH = 50.0
"""Traffic metrics look at vehicles this close to the AV [m]."""
SAME_DIRECTION = math.cos(math.radians(45))
"""Another vehicle drives the AV's way when the cosine of their heading difference exceeds this (45°)."""
HARD_BRAKE = -4.0
"""A human braking harder than this [m/s²] behind the AV counts as a hard brake the AV caused."""
BACKLOG_EVERY = 50
"""Every this many steps, check for demand SUMO could not insert [steps]."""
MAX_EVENTS = 32
"""A command carrying more controller events than this is rejected (``oversized``)."""
MAX_EVENT_CHARS = 8192
"""Longest controller event accepted [characters]."""
WARMUP_STEPS = 2
"""SUMO steps before step 0: the AVs are inserted, then placed at their start poses."""
INSERT_RETRY_STEPS = 50
"""More steps SUMO may take to find room to insert an AV in dense traffic before the run gives up."""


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


@dataclass
class AV:
    """One AV: its plant state and its bookkeeping."""

    id: str
    goal_name: str
    state: np.ndarray
    params: dynamics.VehicleParams
    segment: int = 0
    reached: bool = False
    time_to_goal: float | None = None
    collisions: int = 0
    min_clearance: float = math.inf
    fallback_steps: int = 0
    contacts: set = field(default_factory=set)
    decision_ms: list = field(default_factory=list)
    pid: int | None = None
    speeds: list = field(default_factory=list)
    """The AV's speed [m/s] at every step it was driving (not yet at its goal)."""
    human_speeds: list = field(default_factory=list)
    """Speeds [m/s] of human vehicles on the same stretch (same direction, within TRAFFIC_REACH) at those steps."""
    min_ttc: float = math.inf
    min_lateral: float = math.inf
    hard_brakers: set = field(default_factory=set)
    braking_now: set = field(default_factory=set)
    released: bool = False
    """True while SUMO's own driver model drives the AV (``--fallback sumo``)."""
    plan: tuple = ()
    """The intended path its controller last sent (``Command.plan``), passed on to the other AVs."""
    plan_t0: float = 0.0
    plan_dt: float = 0.0


def _parse_event(text: str) -> object:
    """A controller's event as JSON, or the raw text if it is not JSON (never trusted, never fatal)."""
    try:
        return json.loads(text)
    except ValueError:
        return text[:1000]


def _mean(values: list[float]) -> float | None:
    return round(float(np.mean(values)), 4) if len(values) else None


def _finite_or_none(v: float) -> float | None:
    return None if math.isinf(v) else round(v, 4)


def _pct(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 4) if values else None


class Run:
    """One co-simulation run; build with :meth:`setup`, drive with :meth:`loop`."""

    def __init__(self, cfg: RunConfig, scen: Scenario) -> None:
        self.cfg = cfg
        self.scen = scen
        self.seed = scen.seed if cfg.seed is None else cfg.seed
        self.dt = scen.step_length
        self.steps = cfg.steps if cfg.steps is not None else scen.steps
        self.rng = np.random.default_rng(self.seed)
        self.run_id = cfg.run_id or f"{scen.name}-{secrets.token_hex(4)}"
        # per-AV authority tokens: only the process given an AV's token may command it
        self.tokens = {a.id: secrets.token_hex(16) for a in scen.avs} if cfg.authority else {}
        self.net = networks.resolve(scen.network, scen.source)
        self.noise = np.asarray(scen.process_noise, dtype=float)
        self.noisy = bool(self.noise.any())
        self.avs: dict[str, AV] = {}
        self.humans_seen: set[str] = set()
        self.parked_ids: set[str] = set()
        self.step_ms: list[float] = []
        self.sumo_ms: list[float] = []
        self.overhead_ms: list[float] = []
        self.world = World((), (), np.zeros((0, len(sumo.COLUMNS))))
        """Every non-AV vehicle after the last step (SUMO's view: obs k+1 and the record of step k share it)."""
        self.kinds: list[str] = []
        """``parked`` or ``human``, per row of :attr:`world`."""
        self.t = 0.0
        """SUMO's time [s] when :attr:`world` was read."""
        self.started = False
        self.bus_cfg = cfg.bus
        v = scen.vehicle  # every AV of a scenario shares its VehicleParams: one spec for every observation
        self.spec = VehicleSpec(
            v.length, v.width, v.wheelbase, v.max_accel, v.max_steer, v.max_speed, v.max_reverse_speed
        )
        self.backlogged: set[str] = set()
        self.pending: tuple[int, float, World, list[str]] | None = None
        """Step k's bookkeeping (record, collisions, metrics), done during step k+1's wait for commands."""
        self.in_sumo: set[str] = set()
        self.leaving: list[str] = []
        """AVs past their road's last exit: removed from SUMO once their last step is recorded."""
        """AV ids SUMO has in its network after the last step."""
        self.sumo_driver = cfg.controller == SUMO_DRIVER
        """No controller processes: SUMO's driver model drives every AV (a baseline for traffic metrics)."""
        self.drivable = self._drivable()
        shapely.prepare(self.drivable)  # contains() every step: the prepared form is several times faster
        self._inside: dict[float, Any] = {}
        """Bounding-circle radius [m] → the drivable area shrunk by it (:meth:`_deep_inside`)."""
        self.scenario_text = _read_text(scen.source)
        self.replay: dict[int, list[bytes]] | None = None
        """Replay mode: step → the command payloads the recorded run applied (no bus, no controllers)."""
        self._bnd_cache: dict[int, tuple] = {}
        self.rtt_ms: list[float] = []
        self.dropped = 0
        self.rejected: dict[str, int] = {}
        self.sumo_collisions = 0
        self.alive: set[str] = set()
        self.k = 0
        self.recorded = 0
        """The last step whose rows are in trajectories.csv (``summary.json``'s ``steps``)."""
        self.procs: list[subprocess.Popen] = []
        self._validate()

    # --- setup -------------------------------------------------------------------------------------
    def _validate(self) -> None:
        src = self.scen.source
        lot = self.net.lot
        if self.net.kind == "lot":
            assert lot is not None
            spot_ids = {s.id for s in lot.spots}
            used: dict[str, str] = {}
            for i, a in enumerate(self.scen.avs):
                if a.goal not in spot_ids:
                    raise UserError(
                        f"{src}: field 'av[{i}].goal' = {a.goal!r}: expected a spot of "
                        f"{self.net.name}: {', '.join(sorted(spot_ids))}"
                    )
                visitor = {v for visit in getattr(self.net, "visits", {}).values() for v in visit.areas}
                if self.net.parking_area(a.goal) in visitor:
                    raise UserError(
                        f"{src}: field 'av[{i}].goal' = {a.goal!r}: expected a spot human visitors do not use "
                        f"(visitors park in {', '.join(sorted(v.removeprefix('pa_') for v in visitor))})"
                    )
                used.setdefault(a.goal, f"av[{i}].goal")
            for i, p in enumerate(self.scen.parked):
                if p.spot not in spot_ids or p.spot in used:
                    raise UserError(
                        f"{src}: field 'parked[{i}].spot' = {p.spot!r}: expected a free spot of "
                        f"{self.net.name} (not {', '.join(sorted(used)) or 'any goal'})"
                    )
                used[p.spot] = f"parked[{i}]"
        else:
            for i, a in enumerate(self.scen.avs):
                if a.goal != "exit":
                    raise UserError(
                        f"{src}: field 'av[{i}].goal' = {a.goal!r}: expected \"exit\" on road {self.net.name}"
                    )
            for i, f in enumerate(self.scen.flows):
                bad = flow_problem(self.net, f)
                if bad is not None:
                    raise UserError(f"{src}: field 'flow[{i}].{bad[0]}' = {bad[1]!r}: expected {bad[2]}")

    def _goal(self, av: AV) -> tuple[tuple[float, float, float], str]:
        if self.net.kind == "lot":
            s = self.net.lot.spot(av.goal_name)
            return (s.x, s.y, s.h), "spot"
        seg = self.net.segments[min(av.segment, len(self.net.segments) - 1)]
        e = seg.exit_pose
        return (e.x, e.y, e.h), "exit"

    def _boundary(self, av: AV) -> Any:
        """The AV's lot: the lot itself, or its segment plus the next one.

        DESIGN.md: the lot is segment i plus its overlap into i+1, so the exit edge is a passage, not a wall.
        """
        if self.net.kind == "lot":
            return self.net.boundary
        segs = self.net.segments
        i = min(av.segment, len(segs) - 1)
        if i + 1 >= len(segs):
            return segs[i].polygon
        merged = segs[i].polygon.union(segs[i + 1].polygon)
        return merged if merged.geom_type == "Polygon" else segs[i].polygon

    def _drivable(self) -> Any:
        """Where a footprint is not a wall contact: the lot, or the road with its open ends.

        An AV leaving the last segment, or still behind the first one, is off the road's polygon but has hit
        nothing.
        """
        if self.net.kind != "road" or not self.net.segments:
            return self.net.boundary
        ends = []
        for pose, sign in ((self.net.segments[-1].exit_pose, 1.0), (self.net.segments[0].entry, -1.0)):
            c, s = math.cos(pose.h), math.sin(pose.h)
            ends.append(vehicle_polygon(pose.x + sign * 15 * c, pose.y + sign * 15 * s, pose.h, 30.0, 60.0))
        return self.net.boundary.union(ends[0]).union(ends[1])

    def _deep_inside(self, radius: float) -> Any:
        """The drivable area shrunk by ``radius`` [m] plus DEEP_MARGIN (prepared, cached per radius).

        A vehicle whose footprint fits a circle of ``radius`` around a centre in there cannot touch the edge.
        """
        if radius not in self._inside:
            inner = self.drivable.buffer(-(radius + DEEP_MARGIN))
            shapely.prepare(inner)
            self._inside[radius] = inner
        return self._inside[radius]

    def _boundary_tuple(self, av: AV) -> tuple:
        key = av.segment if self.net.kind == "road" else -1
        if key not in self._bnd_cache:
            coords = list(self._boundary(av).exterior.coords)[:-1]
            self._bnd_cache[key] = tuple((float(x), float(y)) for x, y in coords)
        return self._bnd_cache[key]

    def _sample_starts(self, parked_polys: list) -> dict[str, np.ndarray]:
        """Start states: given poses, or random inside the lot (paper Fig. 8), or the road's entry."""
        p = self.scen.vehicle
        placed = list(parked_polys)
        starts: dict[str, np.ndarray] = {}
        for i, a in enumerate(self.scen.avs):
            if a.start is not None:
                st = dynamics.make_state(a.start.x, a.start.y, a.start.speed, a.start.h)
            elif self.net.kind == "lot":
                lot = self.net.lot
                minx, _, maxx, _ = lot.boundary.bounds
                for _ in range(10_000):
                    x = self.rng.uniform(minx + 3.0, maxx - 3.0)
                    y = self.rng.uniform(
                        lot.aisle_y - lot.aisle_width / 2 + 1.2, lot.aisle_y + lot.aisle_width / 2 - 1.2
                    )
                    h = self.rng.uniform(-math.pi, math.pi)
                    poly = vehicle_polygon(x, y, h, p.length, p.width)
                    if lot.boundary.buffer(-0.5).contains(poly) and all(poly.distance(q) > 1.5 for q in placed):
                        break
                else:
                    raise UserError(f"{self.scen.source}: cannot place av[{i}] at random without overlap")
                st = dynamics.make_state(x, y, self.rng.uniform(0.0, 1.5), h)
            else:
                e = self.net.segments[0].entry
                d = 5.0 + 20.0 * i
                st = dynamics.make_state(e.x + d * math.cos(e.h), e.y + d * math.sin(e.h), 5.0, e.h)
            placed.append(vehicle_polygon(st[0], st[1], st[4], p.length, p.width))
            starts[a.id] = np.asarray(st, dtype=float)
        return starts

    def resolved_config(self) -> dict:
        """Everything needed to rerun this run."""
        return {
            "run_id": self.run_id,
            "scenario": asdict(self.scen),
            "controller": self.cfg.controller,
            "seed": self.seed,
            "steps": self.steps,
            "deadline_ms": self.cfg.deadline_ms,
            "external": self.cfg.external,
            "gui": self.cfg.gui,
            "bus": asdict(self.bus_cfg),
            "schema_version": SCHEMA_VERSION,
            "scenario_toml": self.scenario_text,
        }

    # --- the loop ----------------------------------------------------------------------------------
    def observation(self, av: AV, world: World, kinds: list[str]) -> Observation:
        """Build what ``av`` sees (sumo → bus)."""
        goal, kind = self._goal(av)
        others: list[Vehicle] = []
        if len(world):
            d = world.data
            near = np.flatnonzero(np.hypot(d[:, sumo.X] - av.state[0], d[:, sumo.Y] - av.state[1]) < REACH)
            for j, (x, y, h, _, _, length, width, vx, vy) in zip(near.tolist(), d[near].tolist(), strict=True):
                others.append(Vehicle(world.ids[j], kinds[j], x, y, vx, vy, h, length, width))
        for o in self.avs.values():
            if o.id != av.id and o.id in self.in_sumo:
                s = o.state
                others.append(Vehicle(o.id, "av", *map(float, s), o.params.length, o.params.width,
                                      o.plan, o.plan_t0, o.plan_dt))
        bnd = self._boundary_tuple(av)
        if kind == "exit":
            # the segment as a lot: its "spot" is the free place on the exit edge closest to its middle
            seg = self.net.segments[min(av.segment, len(self.net.segments) - 1)]
            view = lot_view(seg, av.state, others, REACH, av_length=av.params.length, av_width=av.params.width)
            goal = (view.goal.x, view.goal.y, view.goal.h)
        return Observation(
            SCHEMA_VERSION,
            self.run_id,
            self.k,
            self.t,
            self.dt,
            av.id,
            tuple(av.state.tolist()),
            goal,
            kind,
            bnd,
            tuple(others),
            self.spec,
            av.segment,
        )

    def _reject(self, reason: str, av: str, payload: bytes) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self.rec.message("rejected", self.k, av, payload, reason)

    def _accept(self, payload: bytes, key_av: str, got: dict[str, Command]) -> Command | None:
        """Validate one command payload; every rejection is counted by reason and logged, never applied."""
        try:
            cmd = busmod.decode(payload, Command)
        except BadMessage as e:
            self._reject(e.reason, key_av, payload)
            return None
        if cmd.run != self.run_id or cmd.av != key_av or cmd.av not in self.avs:
            self._reject("wrong_run_or_av", key_av, payload)
            return None
        if self.tokens and not hmac.compare_digest(cmd.token, self.tokens[cmd.av]):
            self._reject("bad_token", key_av, payload)
            return None
        if cmd.step != self.k:
            self.dropped += 1
            self.rec.message("dropped", self.k, key_av, payload)
            return None
        if cmd.av in got:
            self._reject("duplicate", key_av, payload)
            return None
        if len(cmd.events) > MAX_EVENTS or any(len(e) > MAX_EVENT_CHARS for e in cmd.events):
            self._reject("oversized", key_av, payload)
            return None
        p = self.avs[cmd.av].params
        if abs(cmd.throttle) > p.max_accel * (1 + 1e-9) or abs(cmd.steer) > p.max_steer * (1 + 1e-9):
            self._reject("out_of_range", key_av, payload)
            return None
        self.rec.message("cmd", self.k, key_av, payload)
        return cmd

    def collect(self, waiting: set[str], t_pub: float) -> dict[str, Command]:
        """Wait for cmd_k of each AV in ``waiting`` until the deadline (bus → plant)."""
        got: dict[str, Command] = {}
        deadline = t_pub + self.cfg.deadline_ms / 1e3
        spin_until = t_pub + 0.002
        while True:
            sample = self.cmd_sub.try_recv()
            if sample is None:
                now = time.perf_counter()
                if len(got) >= len(waiting) or now > deadline:
                    return got
                if now > spin_until:
                    time.sleep(0.0001)
                else:
                    os.sched_yield()  # spin, but let a contending controller process run
                continue
            cmd = self._accept(sample.payload.to_bytes(), busmod.av_from_key(sample.key_expr), got)
            if cmd is None:
                continue
            got[cmd.av] = cmd
            self.rtt_ms.append((time.perf_counter() - t_pub) * 1e3)
            if len(got) >= len(waiting):
                return got

    def tick(self) -> None:
        """One lockstep step."""
        t0 = time.perf_counter()
        # sumo → bus (the world as SUMO left it after the previous step)
        active = [av for av in self.avs.values() if not av.reached]
        t_pub = time.perf_counter()
        for av in active:
            data = busmod.encode(self.observation(av, self.world, self.kinds))
            if self.replay is None and not self.sumo_driver:
                self.obs_pub[av.id].put(data)
            self.rec.message("obs", self.k, av.id, data)
        # the previous step's bookkeeping runs while the controllers decide
        self.flush()
        # bus → plant (or the commands a recorded run applied at this step)
        if self.replay is not None:
            cmds = {}
            for payload in self.replay.get(self.k, []):
                cmd = busmod.decode(payload, Command)
                cmds[cmd.av] = cmd
                self.rec.message("cmd", self.k, cmd.av, payload)
        elif self.sumo_driver:
            cmds = {}
        else:
            waiting = {av.id for av in active if av.id in self.alive}
            cmds = self.collect(waiting, t_pub) if waiting else {}
        # plant → sumo: one bicycle-model step for every AV
        t_now = self.t
        avs = list(self.avs.values())
        sumo_driven: set[str] = set()
        actions = []
        for av in avs:
            cmd = cmds.get(av.id)
            if cmd is not None and cmd.events:
                for e in cmd.events:
                    self.rec.event("controller_event", self.k, t_now, av=av.id, detail=_parse_event(e))
            if cmd is not None and not av.reached:
                actions.append((cmd.throttle, cmd.steer))
                av.decision_ms.append(cmd.compute_ms)
                av.plan, av.plan_t0, av.plan_dt = cmd.plan, cmd.t + cmd.plan_dt, cmd.plan_dt
                continue
            av.plan = ()  # braking (fallback or at its goal): the last plan no longer holds
            actions.append(dynamics.braking_action(av.state, av.params, self.dt))
            if self.sumo_driver and not av.reached:
                sumo_driven.add(av.id)  # baseline runs: SUMO's own driver model in the AV's place
                continue
            if not av.reached:
                av.fallback_steps += 1
                reason = "no_controller" if av.id not in self.alive else "deadline"
                self.rec.event("fallback", self.k, t_now, av=av.id, reason=reason, mode=self.cfg.fallback)
                if self.cfg.fallback == "sumo":
                    sumo_driven.add(av.id)
        # one noise draw for all AVs, as a batched step takes it; then the scalar step per AV (a handful)
        noise = self.rng.normal(0.0, self.noise, size=(len(avs), 5)) if self.noisy else [None] * len(avs)
        for i, av in enumerate(avs):
            if av.id not in self.in_sumo:  # SUMO removed it: its own driver took it to the route's end
                continue
            state = dynamics.step_one(av.state, actions[i], self.scen.vehicle, self.dt, noise[i])
            av.state = np.array(state)
            if av.id in sumo_driven:
                if not av.released:  # SUMO's own driver model takes the AV until commands come back
                    self.sim.release(av.id)
                    av.released = True
                continue
            if av.released:
                self.sim.resume(av.id)
                av.released = False
            self.sim.place(av.id, state[0], state[1], state[4], dynamics.speed_one(state), av.params.length)
        t_sumo = time.perf_counter()
        self.sim.step()
        self.sumo_ms.append((time.perf_counter() - t_sumo) * 1e3)
        self.k += 1
        self.read_world()
        t = self.t
        for av in avs:  # goals and segments now: the next observation depends on them
            if not av.reached:
                self._check_goal(av, t)
        self.pending = (self.k, t, self.world, self.kinds)
        self.step_ms.append((time.perf_counter() - t0) * 1e3)
        # what the lockstep costs beyond SUMO's step and the slowest controller's own compute
        compute = max((c.compute_ms for c in cmds.values()), default=0.0)
        self.overhead_ms.append(self.step_ms[-1] - self.sumo_ms[-1] - compute)

    def flush(self) -> None:
        """Record step k and check its collisions and traffic metrics (deferred into step k+1's wait)."""
        if self.pending is None:
            return
        k, t, world, kinds = self.pending
        with INTERRUPTS.held():  # the step's rows on disk and the count of recorded steps go together
            self.pending = None
            self._record(k, t, world, kinds)
            self.recorded = k
        self._traffic(world, kinds, t)
        self._collisions(world, t)
        for vid in self.leaving:
            if vid in self.in_sumo:
                self.sim.remove(vid)
                self.in_sumo.discard(vid)
                self.rec.event("av_left_network", k, t, av=vid)
        self.leaving.clear()
        if k % BACKLOG_EVERY == 0:
            self._check_backlog()

    def read_world(self) -> None:
        """Read every non-AV vehicle from SUMO (once per step: obs k+1 and the record of step k share it)."""
        self.t = self.sim.time()
        everyone = self.sim.world()
        others, in_sumo = [], set()
        for i, vid in enumerate(everyone.ids):
            av = self.avs.get(vid)
            if av is None:
                others.append(i)
                continue
            in_sumo.add(vid)
            if av.released:  # an AV driven by SUMO's fallback driver: the plant follows SUMO
                x, y, h, v = everyone.data[i, [sumo.X, sumo.Y, sumo.H, sumo.SPEED]].tolist()
                av.state = np.asarray(dynamics.make_state(x, y, v, h), dtype=float)
        self.world = everyone.take(others)
        self.kinds = ["parked" if vid in self.parked_ids else "human" for vid in self.world.ids]
        for vid in sorted(self.in_sumo - in_sumo):
            self._left_network(self.avs[vid])
        self.in_sumo = in_sumo
        self.humans_seen.update(vid for vid, kind in zip(self.world.ids, self.kinds, strict=True) if kind == "human")

    def _left_network(self, av: AV) -> None:
        """SUMO removed an AV (its driver model drove it off the end of its route)."""
        t = self.sim.time()
        self.rec.event("av_left_network", self.k, t, av=av.id)
        if self.net.kind == "road" and not av.reached and av.segment >= len(self.net.segments) - 1:
            self.rec.event("segment_completed", self.k, t, av=av.id, segment=av.segment)
            av.segment = len(self.net.segments)
            av.reached, av.time_to_goal = True, round(self.k * self.dt, 6)
            self.rec.event("goal_reached", self.k, t, av=av.id)

    def _record(self, k: int, t: float, world: World, kinds: list[str]) -> None:
        rows = [
            _ROW % (k, t, av.id, "av", *av.state.tolist(), dynamics.speed_one(av.state))
            for av in self.avs.values()
            if av.id in self.in_sumo
        ]
        # a row of the world is sumo.COLUMNS: x, y, h, speed, accel, length, width, vx, vy
        for vid, kind, (x, y, h, v, _, _, _, vx, vy) in zip(world.ids, kinds, world.data.tolist(), strict=True):
            rows.append(_ROW % (k, t, vid, kind, x, y, vx, vy, h, v))
        self.rec.step_text("".join(rows))

    def _traffic(self, world: World, kinds: list[str], t: float) -> None:
        """Per AV: speed vs humans on the same stretch, time to collision, lateral clearance, hard brakes."""
        for av in self.avs.values():
            if av.reached:
                continue
            x, y, _, _, h = av.state.tolist()
            v_av = dynamics.speed_one(av.state)
            av.speeds.append(abs(v_av))
            if not len(world):
                continue
            # every metric looks at the vehicles within TRAFFIC_REACH only: a handful, one by one
            near = np.flatnonzero(np.hypot(world.data[:, sumo.X] - x, world.data[:, sumo.Y] - y) < TRAFFIC_REACH)
            c, s = math.cos(h), math.sin(h)
            braking = set()
            for j, (wx, wy, wh, v, accel, length, width) in zip(
                near.tolist(), world.data[near, : sumo.VX].tolist(), strict=True
            ):
                human = kinds[j] == "human"
                dx, dy = wx - x, wy - y
                lon, lat = c * dx + s * dy, -s * dx + c * dy
                same_dir = math.cos(wh - h) > SAME_DIRECTION
                if same_dir and human:  # on the same stretch
                    av.human_speeds.append(v)
                # along the AV's axis: gaps ahead/behind in its corridor, and closing speeds
                half_l = (av.params.length + length) / 2
                half_w = (av.params.width + width) / 2
                v_lon = v * math.cos(wh - h)
                corridor = abs(lat) < half_w
                gap = abs(lon) - half_l
                closing = v_av - v_lon if lon > 0 else v_lon - v_av
                if corridor and gap > 0 and closing > 1e-3:
                    av.min_ttc = min(av.min_ttc, gap / closing)
                if abs(lon) < half_l:  # beside
                    av.min_lateral = min(av.min_lateral, max(abs(lat) - half_w, 0.0))
                if corridor and lon < 0 and same_dir and human and accel < HARD_BRAKE:  # braking behind
                    braking.add(world.ids[j])
            for vid in sorted(braking - av.braking_now):
                av.hard_brakers.add(vid)
                self.rec.event("human_hard_brake", self.k, t, av=av.id, human=vid)
            av.braking_now = braking

    def _check_backlog(self) -> None:
        from networks.demand import BACKLOG_WARN, backlog_by_flow

        for flow, n in backlog_by_flow(self.sim.pending_ids()).items():
            if n >= BACKLOG_WARN and flow not in self.backlogged:
                self.backlogged.add(flow)
                self.rec.event(
                    "demand_backlog",
                    self.k,
                    self.sim.time(),
                    flow=flow,
                    pending=n,
                    warning="SUMO cannot insert this flow's demand as given",
                )

    def _collisions(self, world: World, t: float) -> None:
        avs = [a for a in self.avs.values() if a.id in self.in_sumo]  # an AV that left the network hits nothing
        if not avs:
            return
        # footprints (x, y, h, length, width) and their bounding circles: two footprints are at least
        # (centre distance - both radii) apart
        states = [a.state.tolist() for a in avs]
        av_rows = [(s[0], s[1], s[4], a.params.length, a.params.width) for a, s in zip(avs, states, strict=True)]
        av_radius = [0.5 * math.hypot(r[3], r[4]) for r in av_rows]
        w = world.data
        w_radius = 0.5 * np.hypot(w[:, sumo.LENGTH], w[:, sumo.WIDTH])
        for i, av in enumerate(avs):
            x, y, h, length, width = av_rows[i]
            # exact footprint distances for the other AVs and the vehicles within CLEARANCE_REACH, but only
            # where the bounding circles come closer than the AV's clearance so far: the others can neither
            # touch it nor lower its minimum clearance
            reach = av.min_clearance + av_radius[i] + 1e-6
            near = []
            if len(world):
                dist = np.hypot(w[:, sumo.X] - x, w[:, sumo.Y] - y)
                near = np.flatnonzero((dist < CLEARANCE_REACH) & (dist - w_radius < reach)).tolist()
            near_avs = [
                j for j, r in enumerate(av_rows) if j != i and math.hypot(r[0] - x, r[1] - y) - av_radius[j] < reach
            ]
            fp = vehicle_polygon(x, y, h, length, width) if near or near_avs else None
            contacts = set()
            if near or near_avs:
                cols = [sumo.X, sumo.Y, sumo.H, sumo.LENGTH, sumo.WIDTH]
                others = np.concatenate([w[near][:, cols], np.array([av_rows[j] for j in near_avs]).reshape(-1, 5)])
                d = shapely.distance(fp, footprints(*others.T))
                av.min_clearance = min(av.min_clearance, float(d.min()))
                ids = [world.ids[j] for j in near] + [avs[j].id for j in near_avs]
                contacts.update(ids[j] for j in np.flatnonzero(d <= 0.0).tolist())
            # the boundary: a centre deep inside the drivable area (by more than the bounding circle) is inside
            if not av.reached and not shapely.contains_xy(self._deep_inside(av_radius[i]), x, y):
                fp = vehicle_polygon(x, y, h, length, width) if fp is None else fp
                if not self.drivable.contains(fp):
                    contacts.add("boundary")
            for c in sorted(contacts - av.contacts):
                av.collisions += 1
                self.rec.event("collision", self.k, t, av=av.id, other=c)
            av.contacts = contacts
        for c in self.sim.collisions():
            if c.collider in self.avs or c.victim in self.avs:
                self.sumo_collisions += 1
                self.rec.event("sumo_collision", self.k, t, collider=c.collider, victim=c.victim, type=c.kind)

    def _goal_errors(self, av: AV) -> tuple[float, float]:
        goal, kind = self._goal(av)
        return goal_errors(av.state[0], av.state[1], av.state[4], goal, either_way=kind == "spot")

    def _segments_done(self, av: AV) -> int:
        if self.net.kind != "road":
            return 0
        return min(av.segment, len(self.net.segments))

    def _check_goal(self, av: AV, t: float) -> None:
        if self.net.kind == "lot":
            pos, dh = self._goal_errors(av)
            if parked(av.state[0], av.state[1], av.state[4], dynamics.speed_one(av.state), self._goal(av)[0]):
                av.reached, av.time_to_goal = True, round(self.k * self.dt, 6)
                self.rec.event(
                    "goal_reached",
                    self.k,
                    t,
                    av=av.id,
                    position_error_m=round(pos, 4),
                    heading_error_deg=round(math.degrees(dh), 3),
                )
            return
        segs = self.net.segments
        while av.segment < len(segs):
            e = segs[av.segment].exit_pose
            ahead = (av.state[0] - e.x) * math.cos(e.h) + (av.state[1] - e.y) * math.sin(e.h)
            if ahead <= 0:
                break
            self.rec.event("segment_completed", self.k, t, av=av.id, segment=av.segment)
            av.segment += 1
        if av.segment >= len(segs):
            av.reached, av.time_to_goal = True, round(self.k * self.dt, 6)
            self.rec.event("goal_reached", self.k, t, av=av.id)
            # past the road's last exit it leaves, as SUMO's own drivers do at their routes' ends (held
            # there it would be a stopped car at the end of the road), once this step is recorded
            self.leaving.append(av.id)

    def summary(self, interrupted: bool, wall: float, error: str | None = None) -> dict:
        """The summary.json contract."""
        avs = []
        for av in self.avs.values():
            pos, dh = self._goal_errors(av)
            avs.append(
                {
                    "id": av.id,
                    "goal": av.goal_name,
                    "reached": av.reached,
                    "time_to_goal_s": av.time_to_goal,
                    "collisions": av.collisions,
                    "min_clearance_m": None if math.isinf(av.min_clearance) else round(av.min_clearance, 4),
                    "fallback_steps": av.fallback_steps,
                    "controller_pid": av.pid,
                    "position_error_m": round(pos, 4),
                    "heading_error_deg": round(math.degrees(dh), 3),
                    "decision_ms": {"p50": _pct(av.decision_ms, 50), "p99": _pct(av.decision_ms, 99)},
                    "segments_completed": self._segments_done(av),
                    "segments_total": len(self.net.segments),
                    "av_speed_mps": _mean(av.speeds),
                    "human_speed_mps": _mean(av.human_speeds),
                    "min_ttc_s": _finite_or_none(av.min_ttc),
                    "min_lateral_clearance_m": _finite_or_none(av.min_lateral),
                    "human_hard_brakes": len(av.hard_brakers),
                }
            )
        out = {
            "scenario": self.scen.name,
            "controller": self.cfg.controller,
            "seed": self.seed,
            "steps": self.recorded,  # an interrupt between SUMO's step and its recording leaves that step out
            "sim_time_s": round(self.recorded * self.dt, 6),
            "wall_time_s": round(wall, 3),
            "interrupted": interrupted,
            "humans": len(self.humans_seen),
            "collisions": sum(a.collisions for a in self.avs.values()),
            "sumo_collisions": self.sumo_collisions,
            "fallback_steps": sum(a.fallback_steps for a in self.avs.values()),
            "dropped_commands": self.dropped,
            "rejected_messages": dict(sorted(self.rejected.items())),
            "step_ms": {"p50": _pct(self.step_ms, 50), "p99": _pct(self.step_ms, 99)},
            "bus_rtt_ms": {"p50": _pct(self.rtt_ms, 50), "p99": _pct(self.rtt_ms, 99)},
            "sumo_step_ms": {"p50": _pct(self.sumo_ms, 50), "p99": _pct(self.sumo_ms, 99)},
            "overhead_ms": {"p50": _pct(self.overhead_ms, 50), "p99": _pct(self.overhead_ms, 99)},
            "segments_completed": sum(a["segments_completed"] for a in avs),
            "segments_total": sum(a["segments_total"] for a in avs),
            "av_speed_mps": _mean([v for a in self.avs.values() for v in a.speeds]),
            "human_speed_mps": _mean([v for a in self.avs.values() for v in a.human_speeds]),
            "min_ttc_s": _finite_or_none(min((a.min_ttc for a in self.avs.values()), default=math.inf)),
            "min_lateral_clearance_m": _finite_or_none(
                min((a.min_lateral for a in self.avs.values()), default=math.inf)
            ),
            "human_hard_brakes": sum(a["human_hard_brakes"] for a in avs),
            "avs": avs,
            "run_id": self.run_id,
        }
        if error:
            out["error"] = error
        return out

    # --- processes ---------------------------------------------------------------------------------
    def controller_argv(self, av: str, endpoint: list[str]) -> list[str]:
        """The command that starts the controller of ``av``."""
        i = [a.id for a in self.scen.avs].index(av)
        argv = [
            "cosim",
            "controller",
            "--run",
            self.run_id,
            "--av",
            av,
            "--controller",
            self.cfg.controller,
            "--seed",
            str(controller_seed(self.seed, i)),
        ]
        for e in endpoint:
            argv += ["--connect", e]
        if self.cfg.bus.config_file:
            argv += ["--config", str(self.cfg.bus.config_file)]
        return argv


def controller_seed(run_seed: int, index: int) -> int:
    """Seed of the controller process of the scenario's ``index``-th AV in a run seeded ``run_seed``."""
    return run_seed * 1000 + index


def _read_text(path: str) -> str | None:
    try:
        return Path(path).read_text(encoding="utf-8")
    except (OSError, ValueError):
        return None


def _replay_source(run_dir: Path) -> tuple[Scenario, dict, dict[int, list[bytes]]]:
    """The scenario, config and per-step applied commands of a recorded run folder."""
    from cosim.recorder import read_bus_log
    from cosim.scenario import parse, tomllib

    cfg_path = run_dir / "config.json"
    try:
        cfg = json.loads(cfg_path.read_text(encoding="utf-8"))
        text, source = cfg["scenario_toml"], cfg["scenario"]["source"]
        scen = parse(tomllib.loads(text), source, networks.names())
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UserError(f"{cfg_path}: not the config.json of a cosim run ({e})") from None
    replay: dict[int, list[bytes]] = {}
    try:
        for kind, step, _t, _av, _note, payload in read_bus_log(run_dir / "bus.log"):
            if kind == "cmd":
                replay.setdefault(step, []).append(payload)
    except (OSError, ValueError) as e:
        raise UserError(f"{run_dir / 'bus.log'}: cannot read the recorded bus messages ({e})") from None
    return scen, cfg, replay


def run(cfg: RunConfig) -> dict:
    """Run one scenario end to end; returns the summary (also written to ``cfg.out``)."""
    replay = None
    if cfg.replay_from is not None:
        scen, old, replay = _replay_source(Path(cfg.replay_from))
        cfg = replace(
            cfg,
            seed=old["seed"],
            steps=old["steps"],
            controller=f"replay:{old['controller']}",
            run_id=old["run_id"],
            authority=False,
        )
    else:
        scen = load_scenario(cfg.scenario, networks.names())
    r = Run(cfg, scen)
    r.replay = replay
    if replay is not None:
        r.scenario_text = old.get("scenario_toml")
    out = Path(cfg.out)
    if "," in str(out.resolve()):  # SUMO reads comma-separated file lists
        raise UserError(f"--out {out}: SUMO cannot use a folder whose path contains ','")
    built = r.net.build()
    from networks.demand import write_routes

    out.mkdir(parents=True, exist_ok=True)
    routes = write_routes(out / "routes.rou.xml", r.net, scen.flows, scen.parked, r.seed)
    argv = [
        *built.sumo_args(),
        "-r",
        ",".join([str(routes), *scen.route_files]),
        "--step-length",
        str(r.dt),
        "--seed",
        str(r.seed),
        "--collision.action",
        "warn",
        "--collision.mingap-factor",
        "0",
        "--no-step-log",
        "true",
        "--no-warnings",
        "true",
        "--duration-log.disable",
        "true",
    ]
    # the bus: the simulator listens on loopback unless told otherwise, controllers connect to it
    listen = list(cfg.bus.listen) or (
        [] if cfg.bus.connect or cfg.bus.config_file else [f"tcp/127.0.0.1:{busmod.free_tcp_port()}"]
    )
    bus_cfg = BusConfig(cfg.bus.connect, tuple(listen), cfg.bus.config_file)
    r.bus_cfg = bus_cfg
    ctl_endpoints = list(cfg.bus.connect) or [e for e in listen if not e.endswith(":0")]
    t_wall = time.perf_counter()
    interrupted, error = False, None
    with Recorder(out) as rec:
        r.rec = rec
        rec.config(r.resolved_config())
        with ExitStack() as stack:
            try:
                r.sim = sim = stack.enter_context(start_sumo(argv, cfg.gui))
                if replay is None:
                    _open_bus(r, stack, scen)
                _prepare_world(r, sim)
                if replay is None and not r.sumo_driver:
                    _start_controllers(r, out, ctl_endpoints)
                rec.event("start", 0, sim.time(), run_id=r.run_id, avs=list(r.avs))
                r.started = True
                exited: set[int] = set()
                while r.k < r.steps and not all(a.reached for a in r.avs.values()):
                    r.tick()
                    for p in r.procs:
                        if p.pid not in exited and p.poll() is not None:
                            exited.add(p.pid)
                            rec.event("controller_exit", r.k, sim.time(), pid=p.pid, returncode=p.returncode)
            except KeyboardInterrupt:
                interrupted = True
                rec.event("interrupted", r.k, float(r.k * r.dt))
            except FatalError as e:
                interrupted, error = True, str(e)
                rec.event("fatal", r.k, float(r.k * r.dt), error=error)
            except Exception as e:  # a bug: the summary says so, then the traceback shows where
                interrupted, error = True, f"internal error: {e!r}"
                rec.event("fatal", r.k, float(r.k * r.dt), error=error)
                raise
            finally:
                with INTERRUPTS.held():  # a second Ctrl-C waits for the summary and the controllers' stop
                    try:
                        r.flush()  # the last finished step is recorded too
                    except Exception as e:  # never lose the summary to a failing check
                        rec.event("fatal", r.k, float(r.k * r.dt), error=f"recording the last step: {e}")
                    summary = r.summary(interrupted, time.perf_counter() - t_wall, error)
                    rec.summary(summary)
                    stack.close()  # undeclares the simulator's token: controllers stop
                    _stop_controllers(r.procs)
        try:
            plot_trajectories(
                out, r.net.boundary, list(r.net.lot.spots) if r.net.lot else [], list(r.net.segments), list(r.avs)
            )
        except Exception as e:  # a plot must never cost the run its data
            print(f"cosim: could not draw trajectories.png: {e}", file=sys.stderr)
    if error:
        raise FatalError(f"{error} (finished steps and summary kept in {out})")
    return summary


def _open_bus(r: Run, stack: ExitStack, scen: Scenario) -> None:
    """Open the zenoh session, the simulator's token, the liveliness watch, publishers and subscriber."""
    import zenoh

    session = stack.enter_context(busmod.open_session(r.bus_cfg))
    token = session.liveliness().declare_token(busmod.key_sim(r.run_id))
    stack.callback(token.undeclare)

    def on_alive(sample: zenoh.Sample) -> None:
        av = busmod.av_from_key(sample.key_expr)
        if sample.kind == zenoh.SampleKind.DELETE:
            r.alive.discard(av)
            r.rec.event("controller_lost", r.k, float(r.k * r.dt), av=av)
        else:
            r.alive.add(av)
            if r.started:
                r.rec.event("controller_joined", r.k, float(r.k * r.dt), av=av)

    alive_sub = session.liveliness().declare_subscriber(f"cosim/{r.run_id}/ctl/*", on_alive, history=True)
    stack.callback(alive_sub.undeclare)
    r.cmd_sub = session.declare_subscriber(f"cosim/{r.run_id}/av/*/cmd", zenoh.handlers.FifoChannel(1 << 16))
    r.obs_pub = {a.id: session.declare_publisher(busmod.key_obs(r.run_id, a.id)) for a in scen.avs}


def _prepare_world(r: Run, sim: Sumo) -> None:
    """Insert the AVs, let parked cars settle, put the AVs at their start poses."""
    sim.step()  # parked cars and early flows depart
    r.parked_ids = {f"parked_{p.spot}" for p in r.scen.parked}
    parked_polys = [r.net.lot.spot(p.spot).polygon() for p in r.scen.parked] if r.net.lot else []
    starts = r._sample_starts(parked_polys)
    for i, a in enumerate(r.scen.avs):
        sim.add_vehicle(a.id, "av_route", "av", depart_pos=5.0 + 5.5 * i)
        r.avs[a.id] = AV(a.id, a.goal, starts[a.id], r.scen.vehicle)
    for k in range(WARMUP_STEPS + INSERT_RETRY_STEPS):
        if k >= WARMUP_STEPS and all(a in sim.ids() for a in r.avs):
            break
        sim.step()
        for av in r.avs.values():
            if av.id in sim.ids():
                sim.place(av.id, av.state[0], av.state[1], av.state[4], dynamics.speed_one(av.state), av.params.length)
    r.read_world()
    missing = [a for a in r.avs if a not in sim.ids()]
    if missing:
        raise FatalError(f"SUMO could not insert the AVs {missing} on route av_route")


def _start_controllers(r: Run, out: Path, endpoints: list[str]) -> None:
    """Spawn one controller process per AV (or print their commands) and wait until all are alive."""
    avs = list(r.avs)
    if r.cfg.external:
        print(f"cosim: waiting for {len(avs)} controller(s) of run {r.run_id}; start them with:", flush=True)
        for av in avs:
            token = f"COSIM_TOKEN={r.tokens[av]} " if r.tokens else ""
            print("  " + token + " ".join(r.controller_argv(av, endpoints)), flush=True)
    else:
        for av in avs:
            argv = [sys.executable, "-m", "cosim", *r.controller_argv(av, endpoints)[1:]]
            log = open(out / f"controller-{av}.log", "w", encoding="utf-8")
            p = subprocess.Popen(
                argv,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                # the token goes by environment, not argv: other local users can read argv in ps
                env={**os.environ, "PYTHONUNBUFFERED": "1", "COSIM_TOKEN": r.tokens.get(av, "")},
            )
            log.close()
            r.procs.append(p)
            r.avs[av].pid = p.pid
    timeout = r.cfg.connect_timeout_s * (10 if r.cfg.external else 1)
    t0 = time.monotonic()
    while not all(av in r.alive for av in avs):
        dead = [p for p in r.procs if p.poll() is not None]
        if dead:
            raise FatalError(
                f"controller process {dead[0].pid} exited with {dead[0].returncode} before it was "
                f"ready; see {out}/controller-*.log"
            )
        if time.monotonic() - t0 > timeout:
            raise FatalError(f"controllers not ready after {timeout:.0f} s: missing {sorted(set(avs) - r.alive)}")
        time.sleep(0.01)


def _stop_controllers(procs: list[subprocess.Popen]) -> None:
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


class Interrupts:
    """SIGTERM and SIGINT as ``KeyboardInterrupt``, held back while run data is being written.

    The handler raises wherever the main thread is — waiting for the controllers, inside SUMO's step — so
    a stop request never waits for a deadline; inside ``held()`` it is noted and raised when the block
    ends, so a step is never half recorded (its rows on disk but not counted in summary.json's ``steps``:
    a CI run stopped between the two and wrote 53 for 54 recorded steps).
    """

    def __init__(self) -> None:
        self.depth = 0
        self.pending = False

    def handler(self, signum: int, frame: object) -> None:
        """The signal handler: raise now, or note it for the end of the held block."""
        if self.depth:
            self.pending = True
            return
        raise KeyboardInterrupt

    @contextmanager
    def held(self) -> Iterator[None]:
        """A block no stop request interrupts; one that arrived inside is raised at its (outermost) end."""
        self.depth += 1
        try:
            yield
        finally:
            self.depth -= 1
        if not self.depth and self.pending:
            self.pending = False
            raise KeyboardInterrupt


INTERRUPTS = Interrupts()
"""The one handler ``cosim run`` installs; without it (``run`` called from Python) ``held`` only counts."""


def main(cfg: RunConfig) -> int:
    """``cosim run``: returns the exit code; prints where the results are."""
    # SIGINT too, explicitly: a process started with SIGINT ignored (a background job, or a parent that
    # ignores it — seen in the full test suite) would otherwise never get Python's KeyboardInterrupt
    old = {sig: signal.signal(sig, INTERRUPTS.handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        s = run(cfg)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    reached = sum(a["reached"] for a in s["avs"])
    print(
        f"cosim: {s['scenario']} with {s['controller']}: {s['steps']} steps, {reached}/{len(s['avs'])} AVs at "
        f"their goal, {s['collisions']} collisions, {s['fallback_steps']} fallback steps, "
        f"step p50 {s['step_ms']['p50']} ms{' (interrupted)' if s['interrupted'] else ''}"
    )
    print(f"cosim: results in {Path(cfg.out).resolve()}")
    return 130 if s["interrupted"] else 0
