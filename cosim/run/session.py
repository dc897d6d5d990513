"""One run end to end: check the input, set up the collaborators in order, drive the clock, write the summary.

The summary is always written, with the run's status: ``finished``, ``interrupted`` by a signal, or
``failed`` with the error.
"""

from __future__ import annotations

import secrets
import subprocess
import sys
import time
from contextlib import ExitStack
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

import networks
from cosim.core.errors import FatalError, UserError
from cosim.recorder import Recorder, complete_bus_log, plot_trajectories
from cosim.run import config as configmod
from cosim.run import procs as procmod
from cosim.run import setup
from cosim.run.area import Area
from cosim.run.clock import Clock
from cosim.run.commands import CommandSource, LiveBus, Recorded, SumoDriver
from cosim.run.config import RUN_FILES, SUMO_DRIVER, RunConfig
from cosim.run.goals import Goals
from cosim.run.junction import JunctionMetrics
from cosim.run.metrics import Backlog, Collisions, Timings
from cosim.run.observe import Observer, vehicle_spec
from cosim.run.plant import plants
from cosim.run.signals import INTERRUPTS
from cosim.run.summary import summary
from cosim.run.world import WorldView
from cosim.scenario import Scenario, validate
from cosim.scenario import load as load_scenario
from cosim.sumo import start as start_sumo
from cosim.viz.plot import drawn_segments, network_background

DEADLINE_WARN = 0.05
"""Deadline misses above this share of the AVs' driving steps are a warning on the terminal."""


def warn(text: str) -> None:
    """A warning the user must see: one line on stderr."""
    print(f"cosim: warning: {text}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Plan:
    """What a run is, once its input is checked: nothing is written before this exists."""

    cfg: RunConfig
    scen: Scenario
    net: Any
    scenario_text: str | None
    replay: dict[int, list[bytes]] | None
    """Replay: step → the command payloads the recorded run applied."""
    replay_note: dict | None
    """Replay: where from, and whether only a complete prefix is replayed (summary.json ``replay``)."""


def plan(cfg: RunConfig) -> Plan:
    """Load and check everything a run needs before any file or process exists."""
    replay = note = None
    if cfg.replay_from is not None:
        run_dir = Path(cfg.replay_from)
        scen, old, _ = setup.replay_source(run_dir, read_log=False)
        scan = complete_bus_log(run_dir / "bus.log", cfg.partial)
        replay = {}
        for kind, step, _t, _av, _note, payload in scan.records:
            if kind == "cmd" and (scan.complete() or step <= scan.last_step):
                replay.setdefault(step, []).append(payload)
        steps = min(old["steps"], scan.closed) if scan.complete() else scan.last_step + 1
        note = {"from": str(run_dir.resolve()), "partial": not scan.complete(), "steps": steps,
                **({} if scan.complete() else {"problem": scan.problem, "last_complete_step": scan.last_step})}
        cfg = replace(cfg, seed=old["seed"], steps=steps, controller=f"replay:{old['controller']}",
                      run_id=old["run_id"], authority=False, all_steps=old.get("all_steps", False))
        text = old.get("scenario_toml")
    else:
        scen = load_scenario(cfg.scenario, networks.names())
        text = setup.read_text(scen.source)
    configmod.check(cfg)
    net = setup.with_av_routes(scen, networks.resolve(scen.network, scen.source))
    validate(scen, net)
    return Plan(cfg, scen, net, text, replay, note)


def _clear(out: Path) -> None:
    """``--force``: remove an earlier run's files from ``out``."""
    for name in (*RUN_FILES, "routes.rou.xml", "trajectories.png"):
        (out / name).unlink(missing_ok=True)
    for p in out.glob("controller-*.log"):
        p.unlink()
    for p in out.glob("*.tmp"):
        p.unlink()


def run(cfg: RunConfig) -> dict:
    """Run one scenario end to end; returns the summary (also written to ``cfg.out``)."""
    p = plan(cfg)
    cfg, scen, net = p.cfg, p.scen, p.net
    seed = scen.seed if cfg.seed is None else cfg.seed
    steps = cfg.steps if cfg.steps is not None else scen.steps
    dt = scen.step_length
    mismatch = plants(scen, steps)  # checks the delays against --steps before anything is written
    rng = np.random.default_rng(seed)
    run_id = cfg.run_id or f"{scen.name}-{secrets.token_hex(4)}"
    # per-AV authority tokens: only the process given an AV's token may command it
    tokens = {a.id: secrets.token_hex(16) for a in scen.avs} if cfg.authority else {}
    area = Area(net)
    out = Path(cfg.out)
    built = net.build()
    from networks.demand import write_routes

    try:
        out.mkdir(parents=True, exist_ok=True)
        if cfg.force:
            _clear(out)
        routes = write_routes(out / "routes.rou.xml", net, scen.flows, scen.parked, seed)
    except OSError as e:
        raise UserError(f"--out {out}: cannot write there ({e.strerror})") from None
    argv = setup.sumo_argv(built, routes, scen, dt, seed)
    bus_cfg, endpoints = setup.bus_config(cfg.bus)
    live = p.replay is None and cfg.controller != SUMO_DRIVER
    t_wall = time.perf_counter()
    status, error, user_error = "finished", None, None
    clock: Clock | None = None
    view: WorldView | None = None
    avs: dict = {}
    procs: list[subprocess.Popen] = []
    with Recorder(out) as rec:
        rec.config(setup.resolved_config(cfg, scen, run_id, seed, steps, bus_cfg, p.scenario_text))
        goals = Goals(net, rec, dt)
        collisions = Collisions(area, rec)
        source: CommandSource = SumoDriver() if p.replay is None else Recorded(p.replay, rec)
        with ExitStack() as stack:
            try:
                sim = stack.enter_context(start_sumo(argv, cfg.gui))
                if live:
                    params = {a.id: scen.vehicle for a in scen.avs}
                    source = LiveBus.open(stack, bus_cfg, run_id, params, tokens, rec, cfg.deadline_ms, dt)
                avs = setup.insert_avs(sim, scen, net, rng)
                view = WorldView(sim, avs, {f"parked_{q.spot}" for q in scen.parked}, goals)
                view.read(0)
                setup.check_inserted(sim, avs)
                if live:
                    _start_controllers(cfg, scen, run_id, seed, bus_cfg, endpoints, tokens, out, avs, procs, source)
                rec.event("start", 0, sim.time(), run_id=run_id, avs=list(avs))
                junctions = JunctionMetrics({a: net.segments_of(a) for a in avs})
                observer = Observer(net, area, goals, vehicle_spec(scen.vehicle), run_id, dt)
                clock = Clock(sim=sim, rec=rec, source=source, avs=avs, view=view, observer=observer, goals=goals,
                              collisions=collisions, backlog=Backlog(rec, warn), rng=rng,
                              noise=np.asarray(scen.process_noise, dtype=float), dt=dt, fallback=cfg.fallback,
                              mismatch=mismatch, junctions=junctions)
                clock.loop(steps, procs, cfg.all_steps)
            except KeyboardInterrupt:
                status = "interrupted"
                rec.event("interrupted", _step(clock), _step(clock) * dt)
            except (FatalError, UserError) as e:
                status, error = "failed", str(e)
                user_error = e if isinstance(e, UserError) else None
                rec.event("fatal", _step(clock), _step(clock) * dt, error=error)
            except Exception as e:  # a bug: the summary says so, then the traceback shows where
                status, error = "failed", f"internal error: {e!r}"
                rec.event("fatal", _step(clock), _step(clock) * dt, error=error)
                raise
            finally:
                with INTERRUPTS.held():  # a second Ctrl-C waits for the summary and the controllers' stop
                    if clock is not None:
                        try:
                            clock.flush()  # the last finished step is recorded too
                        except Exception as e:  # never lose the summary to a failing check
                            rec.event("fatal", clock.k, clock.k * dt, error=f"recording the last step: {e}")
                        _warn_deadlines(clock, rec, cfg.deadline_ms)
                    files = rec.finish(_step(clock), status)
                    s = summary(
                        scenario=scen.name, controller=cfg.controller, seed=seed, run_id=run_id, dt=dt,
                        recorded=clock.recorded if clock else 0, wall=time.perf_counter() - t_wall,
                        status=status, error=error, avs=list(avs.values()), goals=goals,
                        humans=len(view.humans_seen) if view else 0,
                        collisions=collisions, source=source, timings=clock.timings if clock else Timings(),
                        junctions=clock.junctions if clock else None,
                    )
                    s["files"] = files
                    if p.replay_note is not None:
                        s["replay"] = p.replay_note
                    rec.summary(s)
                    stack.close()  # undeclares the simulator's token: controllers stop
                    procmod.stop(procs)
        try:
            if cfg.plot:
                spots = list(net.lot.spots) if net.lot else []
                plot_trajectories(out, net.boundary, spots, drawn_segments(net, list(avs)), list(avs),
                                  network_background(net))
        except Exception as e:  # a plot must never cost the run its data
            print(f"cosim: could not draw trajectories.png: {e}", file=sys.stderr)
    if user_error is not None:
        raise UserError(f"{user_error} (run folder {out}: summary.json status failed)")
    if error:
        raise FatalError(f"{error} (finished steps and summary kept in {out})")
    return s


def _step(clock: Clock | None) -> int:
    return clock.k if clock else 0


def _warn_deadlines(clock: Clock, rec: Recorder, deadline_ms: float) -> None:
    """Deadline misses above DEADLINE_WARN of the driving AV-steps: a ``warning`` event and a terminal line."""
    missed = clock.fallbacks.get("deadline", 0)
    if clock.driven and missed > DEADLINE_WARN * clock.driven:
        text = (f"{missed} of {clock.driven} AV-steps ({100 * missed / clock.driven:.1f} %) missed the "
                f"{deadline_ms:g} ms deadline and got the fallback (fallback events in events.jsonl)")
        rec.event("warning", clock.k, clock.k * clock.dt, warning=text)
        warn(text)


def _start_controllers(cfg: RunConfig, scen: Scenario, run_id: str, seed: int, bus_cfg: Any, endpoints: Any,
                       tokens: dict, out: Path, avs: dict, procs: list, source: LiveBus) -> None:
    """Spawn one controller process per AV (or print their commands) and wait until all are alive."""
    ctl = procmod.Controllers(run_id, cfg.controller, seed, tuple(a.id for a in scen.avs), bus_cfg, endpoints, tokens)
    if cfg.external:
        ctl.print_commands()
    else:
        for av, proc in ctl.spawn(out).items():
            procs.append(proc)
            avs[av].link.pid = proc.pid
    timeout = cfg.connect_timeout_s * (10 if cfg.external else 1)
    procmod.wait_ready(source.alive, list(avs), procs, timeout, out)


def main(cfg: RunConfig) -> int:
    """``cosim run``: returns the exit code; prints where the results are."""
    with INTERRUPTS.installed():
        s = run(cfg)
    reached = sum(a["reached"] for a in s["avs"])
    partial = s.get("replay", {}).get("partial")
    print(
        f"cosim: {s['scenario']} with {s['controller']}: {s['steps']} steps, {reached}/{len(s['avs'])} AVs at "
        f"their goal, {s['collisions']} collisions, {s['fallback_steps']} fallback steps, "
        f"step p50 {s['step_ms']['p50']} ms{' (interrupted)' if s['interrupted'] else ''}"
        f"{' (partial replay: the complete steps of a truncated bus.log)' if partial else ''}"
    )
    print(f"cosim: results in {Path(cfg.out).resolve()}")
    return 130 if s["status"] == "interrupted" else 0
