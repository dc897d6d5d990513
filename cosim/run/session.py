"""One run end to end: set up the collaborators in order, drive the clock, always write the summary."""

from __future__ import annotations

import secrets
import subprocess
import sys
import time
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

import numpy as np

import networks
from cosim.core.errors import FatalError, UserError
from cosim.recorder import Recorder, plot_trajectories
from cosim.run import procs as procmod
from cosim.run import setup
from cosim.run.area import Area
from cosim.run.clock import Clock
from cosim.run.commands import CommandSource, LiveBus, Recorded, SumoDriver
from cosim.run.config import SUMO_DRIVER, RunConfig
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


def run(cfg: RunConfig) -> dict:
    """Run one scenario end to end; returns the summary (also written to ``cfg.out``)."""
    replay = None
    scenario_text = None
    if cfg.replay_from is not None:
        scen, old, replay = setup.replay_source(Path(cfg.replay_from))
        cfg = replace(cfg, seed=old["seed"], steps=old["steps"], controller=f"replay:{old['controller']}",
                      run_id=old["run_id"], authority=False)
        scenario_text = old.get("scenario_toml")
    else:
        scen = load_scenario(cfg.scenario, networks.names())
        scenario_text = setup.read_text(scen.source)
    net = networks.resolve(scen.network, scen.source)
    validate(scen, net)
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
    if "," in str(out.resolve()):  # SUMO reads comma-separated file lists
        raise UserError(f"--out {out}: SUMO cannot use a folder whose path contains ','")
    built = net.build()
    from networks.demand import write_routes

    out.mkdir(parents=True, exist_ok=True)
    routes = write_routes(out / "routes.rou.xml", net, scen.flows, scen.parked, seed)
    argv = setup.sumo_argv(built, routes, scen, dt, seed)
    bus_cfg, endpoints = setup.bus_config(cfg.bus)
    live = replay is None and cfg.controller != SUMO_DRIVER
    t_wall = time.perf_counter()
    interrupted, error = False, None
    step = 0
    clock: Clock | None = None
    avs: dict = {}
    procs: list[subprocess.Popen] = []
    with Recorder(out) as rec:
        rec.config(setup.resolved_config(cfg, scen, run_id, seed, steps, bus_cfg, scenario_text))
        goals = Goals(net, rec, dt)
        collisions = Collisions(area, rec)
        source: CommandSource = SumoDriver() if replay is None else Recorded(replay, rec)
        view = None
        with ExitStack() as stack:
            try:
                sim = stack.enter_context(start_sumo(argv, cfg.gui))
                if live:
                    params = {a.id: scen.vehicle for a in scen.avs}
                    source = LiveBus.open(stack, bus_cfg, run_id, params, tokens, rec, cfg.deadline_ms, dt)
                avs = setup.insert_avs(sim, scen, net, rng)
                view = WorldView(sim, avs, {f"parked_{p.spot}" for p in scen.parked}, goals)
                view.read(0)
                setup.check_inserted(sim, avs)
                if live:
                    _start_controllers(cfg, scen, run_id, seed, bus_cfg, endpoints, tokens, out, avs, procs, source)
                rec.event("start", 0, sim.time(), run_id=run_id, avs=list(avs))
                junctions = JunctionMetrics(net.segments, list(avs))
                observer = Observer(net, area, goals, vehicle_spec(scen.vehicle), run_id, dt)
                clock = Clock(sim=sim, rec=rec, source=source, avs=avs, view=view, observer=observer, goals=goals,
                              collisions=collisions, backlog=Backlog(rec), rng=rng,
                              noise=np.asarray(scen.process_noise, dtype=float), dt=dt, fallback=cfg.fallback,
                              mismatch=mismatch, junctions=junctions)
                clock.loop(steps, procs)
            except KeyboardInterrupt:
                interrupted = True
                step = clock.k if clock else 0
                rec.event("interrupted", step, float(step * dt))
            except FatalError as e:
                interrupted, error = True, str(e)
                step = clock.k if clock else 0
                rec.event("fatal", step, float(step * dt), error=error)
            except Exception as e:  # a bug: the summary says so, then the traceback shows where
                interrupted, error = True, f"internal error: {e!r}"
                step = clock.k if clock else 0
                rec.event("fatal", step, float(step * dt), error=error)
                raise
            finally:
                with INTERRUPTS.held():  # a second Ctrl-C waits for the summary and the controllers' stop
                    if clock is not None:
                        try:
                            clock.flush()  # the last finished step is recorded too
                        except Exception as e:  # never lose the summary to a failing check
                            step = clock.k
                            rec.event("fatal", step, float(step * dt), error=f"recording the last step: {e}")
                    s = summary(
                        scenario=scen.name, controller=cfg.controller, seed=seed, run_id=run_id, dt=dt,
                        recorded=clock.recorded if clock else 0, wall=time.perf_counter() - t_wall,
                        interrupted=interrupted, error=error, avs=list(avs.values()), goals=goals,
                        n_segments=len(net.segments), humans=len(view.humans_seen) if view else 0,
                        collisions=collisions, source=source, timings=clock.timings if clock else Timings(),
                        junctions=clock.junctions if clock else None,
                    )
                    rec.summary(s)
                    stack.close()  # undeclares the simulator's token: controllers stop
                    procmod.stop(procs)
        try:
            plot_trajectories(out, net.boundary, list(net.lot.spots) if net.lot else [], list(net.segments), list(avs))
        except Exception as e:  # a plot must never cost the run its data
            print(f"cosim: could not draw trajectories.png: {e}", file=sys.stderr)
    if error:
        raise FatalError(f"{error} (finished steps and summary kept in {out})")
    return s


def _start_controllers(cfg: RunConfig, scen: Scenario, run_id: str, seed: int, bus_cfg, endpoints, tokens,  # noqa: ANN001
                       out: Path, avs: dict, procs: list, source: LiveBus) -> None:
    """Spawn one controller process per AV (or print their commands) and wait until all are alive."""
    ctl = procmod.Controllers(run_id, cfg.controller, seed, tuple(a.id for a in scen.avs), bus_cfg, endpoints, tokens)
    if cfg.external:
        ctl.print_commands()
    else:
        for av, p in ctl.spawn(out).items():
            procs.append(p)
            avs[av].link.pid = p.pid
    timeout = cfg.connect_timeout_s * (10 if cfg.external else 1)
    procmod.wait_ready(source.alive, list(avs), procs, timeout, out)


def main(cfg: RunConfig) -> int:
    """``cosim run``: returns the exit code; prints where the results are."""
    with INTERRUPTS.installed():
        s = run(cfg)
    reached = sum(a["reached"] for a in s["avs"])
    print(
        f"cosim: {s['scenario']} with {s['controller']}: {s['steps']} steps, {reached}/{len(s['avs'])} AVs at "
        f"their goal, {s['collisions']} collisions, {s['fallback_steps']} fallback steps, "
        f"step p50 {s['step_ms']['p50']} ms{' (interrupted)' if s['interrupted'] else ''}"
    )
    print(f"cosim: results in {Path(cfg.out).resolve()}")
    return 130 if s["interrupted"] else 0
