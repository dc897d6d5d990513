"""Run setup: the resolved options, the SUMO command line and demand, start poses, inserting the AVs."""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

import networks
from cosim.core import bus as busmod
from cosim.core import dynamics
from cosim.core.bus import SCHEMA_VERSION, BusConfig
from cosim.core.errors import FatalError, UserError
from cosim.run.config import RunConfig
from cosim.run.vehicles import AV
from cosim.scenario import Scenario
from networks.geometry import vehicle_polygon

WARMUP_STEPS = 2
"""SUMO steps before step 0: the AVs are inserted, then placed at their start poses."""
INSERT_RETRY_STEPS = 50
"""More steps SUMO may take to find room to insert an AV in dense traffic before the run gives up."""


def read_text(path: str) -> str | None:
    """A file's text, or None if it cannot be read."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except (OSError, ValueError):
        return None


def bus_config(cfg: BusConfig) -> tuple[BusConfig, tuple[str, ...]]:
    """The simulator's bus settings and the endpoints its controllers connect to.

    The simulator listens on a free loopback port unless told otherwise.
    """
    listen = list(cfg.listen) or ([] if cfg.connect or cfg.config_file else [f"tcp/127.0.0.1:{busmod.free_tcp_port()}"])
    endpoints = list(cfg.connect) or [e for e in listen if not e.endswith(":0")]
    return BusConfig(cfg.connect, tuple(listen), cfg.config_file), tuple(endpoints)


def resolved_config(cfg: RunConfig, scen: Scenario, run_id: str, seed: int, steps: int, bus: BusConfig,
                    scenario_text: str | None) -> dict:
    """Everything needed to rerun this run (``config.json``)."""
    return {
        "run_id": run_id,
        "scenario": asdict(scen),
        "controller": cfg.controller,
        "seed": seed,
        "steps": steps,
        "deadline_ms": cfg.deadline_ms,
        "external": cfg.external,
        "gui": cfg.gui,
        "all_steps": cfg.all_steps,
        "bus": asdict(bus),
        "schema_version": SCHEMA_VERSION,
        "scenario_toml": scenario_text,
    }


def sumo_argv(built: Any, routes: Path, scen: Scenario, dt: float, seed: int) -> list[str]:
    """SUMO's command line: the built network, the generated demand plus the scenario's route files."""
    return [
        *built.sumo_args(),
        "-r",
        ",".join([str(routes), *scen.route_files]),
        "--step-length",
        str(dt),
        "--seed",
        str(seed),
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


def with_av_routes(scen: Scenario, net: Any) -> Any:
    """``net`` with the ``[[av]]`` tables' own routes (``route`` or ``from``/``to``), each checked and segmented.

    :class:`UserError` naming the field: an edge not in the network, no route between ``from`` and ``to``,
    a route on a network that is not a SUMO network, an edge too narrow for the AV.
    """
    from networks.segmenter import LATERAL_MARGIN
    from networks.spec import TableReader
    from networks.sumonet import av_route
    from networks.sumonet import with_av_routes as segmented

    routes: dict[str, list[str]] = {}
    for i, a in enumerate(scen.avs):
        if not a.route and a.ends is None:
            continue
        table = {"route": list(a.route)} if a.route else {"from": a.ends[0], "to": a.ends[1]}
        r = TableReader(scen.source, table, f"av[{i}].")
        if getattr(net, "graph", None) is None:
            key = "route" if a.route else "from"
            raise r.fail(key, table[key], f"only on a SUMO network ([network] kind \"sumo\" or a junction "
                                          f"scene); {net.name} has one route for every AV")  # fmt: skip
        routes[a.id] = av_route(r, net.graph)
    try:
        return segmented(net, routes, scen.vehicle)
    except ValueError as e:
        need = scen.vehicle.width + 2 * LATERAL_MARGIN
        raise UserError(f"{scen.source}: [[av]]: an AV's route: {e} (needs {need:g} m)") from None


def _queue(scen: Scenario, net: Any) -> list[int]:
    """Each AV's place in the queue of AVs that start on the same edge (0: the first)."""
    seen: dict[str, int] = {}
    out = []
    for a in scen.avs:
        first = net.route_of(a.id)[0] if net.kind == "road" else ""
        out.append(seen.get(first, 0))
        seen[first] = out[-1] + 1
    return out


def sample_starts(scen: Scenario, net: Any, rng: np.random.Generator, parked_polys: list) -> dict[str, np.ndarray]:
    """Start states: given poses, or random inside the lot (paper Fig. 8), or the road's entry."""
    p = scen.vehicle
    placed = list(parked_polys)
    starts: dict[str, np.ndarray] = {}
    queue = _queue(scen, net)
    for i, a in enumerate(scen.avs):
        if a.start is not None:
            st = dynamics.make_state(a.start.x, a.start.y, a.start.speed, a.start.h)
        elif net.kind == "lot":
            lot = net.lot
            minx, _, maxx, _ = lot.boundary.bounds
            for _ in range(10_000):
                x = rng.uniform(minx + 3.0, maxx - 3.0)
                y = rng.uniform(lot.aisle_y - lot.aisle_width / 2 + 1.2, lot.aisle_y + lot.aisle_width / 2 - 1.2)
                h = rng.uniform(-math.pi, math.pi)
                poly = vehicle_polygon(x, y, h, p.length, p.width)
                if lot.boundary.buffer(-0.5).contains(poly) and all(poly.distance(q) > 1.5 for q in placed):
                    break
            else:
                raise UserError(f"{scen.source}: cannot place av[{i}] at random without overlap")
            st = dynamics.make_state(x, y, rng.uniform(0.0, 1.5), h)
        else:
            e = net.segments_of(a.id)[0].entry
            d = 5.0 + 20.0 * queue[i]
            st = dynamics.make_state(e.x + d * math.cos(e.h), e.y + d * math.sin(e.h), 5.0, e.h)
        placed.append(vehicle_polygon(st[0], st[1], st[4], p.length, p.width))
        starts[a.id] = np.asarray(st, dtype=float)
    return starts


def insert_avs(sim: Any, scen: Scenario, net: Any, rng: np.random.Generator) -> dict[str, AV]:
    """Let parked cars depart, insert the AVs on their routes and put them at their start poses."""
    from networks.demand import AV_ROUTE_ID, av_route_id

    sim.step()  # parked cars and early flows depart
    parked_polys = [net.lot.spot(p.spot).polygon() for p in scen.parked] if net.lot else []
    starts = sample_starts(scen, net, rng, parked_polys)
    avs: dict[str, AV] = {}
    queue = _queue(scen, net)
    for i, a in enumerate(scen.avs):
        route = av_route_id(a.id) if a.id in net.av_routes else AV_ROUTE_ID
        sim.add_vehicle(a.id, route, "av", depart_pos=5.0 + 5.5 * queue[i])
        avs[a.id] = AV.at(a.id, a.goal, starts[a.id], scen.vehicle, a.direction)
    for k in range(WARMUP_STEPS + INSERT_RETRY_STEPS):
        if k >= WARMUP_STEPS and all(a in sim.ids() for a in avs):
            break
        sim.step()
        for av in avs.values():
            if av.id in sim.ids():
                s = av.plant.state
                sim.place(av.id, s[0], s[1], s[4], dynamics.speed_one(s), av.plant.params.length)
    return avs


def check_inserted(sim: Any, avs: dict[str, AV]) -> None:
    """FatalError if SUMO has not inserted every AV."""
    missing = [a for a in avs if a not in sim.ids()]
    if missing:
        raise FatalError(f"SUMO could not insert the AVs {missing} on their routes")


def replay_source(run_dir: Path, read_log: bool = True) -> tuple[Scenario, dict, dict[int, list[bytes]]]:
    """The scenario, config and (``read_log``) per-step applied commands of a recorded run folder."""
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
    if not read_log:
        return scen, cfg, replay
    try:
        for kind, step, _t, _av, _note, payload in read_bus_log(run_dir / "bus.log"):
            if kind == "cmd":
                replay.setdefault(step, []).append(payload)
    except (OSError, ValueError) as e:
        raise UserError(f"{run_dir / 'bus.log'}: cannot read the recorded bus messages ({e})") from None
    return scen, cfg, replay
