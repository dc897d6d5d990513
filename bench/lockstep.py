"""Lockstep benchmark: SUMO alone vs the full SUMO ⇄ zenoh ⇄ controller step, side by side in one run.

For each human count N (default 0, 10, 100, 500) on an unmarked road with one AV:

1. ``sumo``: the same network and demand in libsumo without the bus: the AV is placed with moveToXY each
   step as the plant would, vehicles are read; we time SUMO's step (what ``cosim run`` calls SUMO's step).
2. ``lockstep``: ``cosim run`` of the same scenario with the reference controller in its own process; from
   its summary: whole step, SUMO's step inside the loop, controller compute, bus RTT and the overhead
   (whole step − SUMO step − controller compute, per step).
3. ``zenoh``: a Python ping-pong over zenoh between two processes on loopback (the floor of the RTT).

N humans are inserted at t = 0 spread over both directions (types cycle car, truck, motorcycle) and stay
on the road for the measured steps; the road is ``unmarked-road-long`` (5 km, same cross-section as
``unmarked-road``) when available, since 500 vehicles on 1 km of two lanes is jam density.

Run: ``python bench/lockstep.py`` (``--humans 0,10 --steps 300`` to choose). Prints a table; results and
the command are recorded in docs/performance.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import networks

TYPES = ("car", "truck", "motorcycle")


def humans_routes(net: networks.Network, n: int, path: Path, seed: int) -> Path:
    """N vehicles at t=0 spread over both directions' edges, each routed to its direction's last edge."""
    rng = np.random.default_rng(seed)
    east = [e.id for e in net.source.edges if e.id.startswith("e")]
    west = [e.id for e in net.source.edges if e.id.startswith("w")]
    lines = ["<routes>"]
    for i in range(n):
        edges = east if i % 2 == 0 else west
        # from the second edge on (the AV is inserted on the first), up to 60 % of the road: they are
        # still on it after the measured steps
        j = int(rng.integers(1, max(2, int(len(edges) * 0.6))))
        lines.append(
            f'  <vehicle id="bench_{TYPES[i % 3]}_{i}" type="{TYPES[i % 3]}" depart="0" departPos="random_free" '
            f'departLane="best" departPosLat="random" departSpeed="desired">'
            f'<route edges="{" ".join(edges[j:])}"/></vehicle>'
        )
    lines.append("</routes>")
    path.write_text("\n".join(lines) + "\n")
    return path


def scenario_file(tmp: Path, network: str, n: int, steps: int) -> Path:
    routes = humans_routes(networks.get(network), n, tmp / f"humans-{n}.rou.xml", seed=n)
    p = tmp / f"bench-{n}.toml"
    p.write_text(
        f'name = "bench-{n}"\nnetwork = "{network}"\nseed = 1\nstep_length = 0.1\nsteps = {steps}\n'
        f'route_files = ["{routes.name}"]\n[[av]]\nid = "av0"\ngoal = "exit"\n'
    )
    return p


def sumo_alone(scenario: Path, steps: int) -> dict:
    """Worker: the scenario in libsumo with the AV placed each step, no bus; per-step SUMO time."""
    import math

    from cosim.core import dynamics
    from cosim.scenario import load
    from cosim.sumo import start
    from networks.demand import write_routes

    scen = load(scenario)
    net = networks.get(scen.network)
    built = net.build()
    routes = write_routes(scenario.parent / "alone.rou.xml", net, [], [], 1)
    argv = [*built.sumo_args(), "-r", ",".join([str(routes), *scen.route_files]), "--step-length", "0.1",
            "--seed", "1", "--collision.action", "warn", "--no-step-log", "true", "--no-warnings", "true"]
    p = dynamics.VehicleParams()
    with start(argv) as sim:
        sim.step()
        sim.add_vehicle("av0", "av_route", "av", 5.0)
        e = net.segments[0].entry
        state = dynamics.make_state(e.x + 5, e.y, 5.0, e.h)
        t_step, n_seen = [], []
        for _ in range(steps + 2):
            state = dynamics.step(state, np.zeros(2), p, 0.1)
            if "av0" in sim.ids():
                sim.place("av0", state[0], state[1], state[4], float(dynamics.speed(state)), p.length)
            t0 = time.perf_counter()
            sim.step()
            t_step.append((time.perf_counter() - t0) * 1e3)
            n_seen.append(len(sim.vehicles()) - 1)
        assert not math.isnan(t_step[0])
    t = t_step[2:]
    return {"p50": float(np.percentile(t, 50)), "p99": float(np.percentile(t, 99)), "humans": int(np.median(n_seen))}


def zenoh_pingpong(n: int = 2000) -> dict:
    """Worker: Python zenoh ping-pong between this process and a child on loopback; RTT percentiles."""
    from cosim.core import bus

    ep = f"tcp/127.0.0.1:{bus.free_tcp_port()}"
    child = subprocess.Popen([sys.executable, __file__, "--worker", "pong", "--endpoint", ep])
    try:
        with bus.open_session(bus.BusConfig(listen=(ep,))) as s:
            alive = s.liveliness().declare_subscriber("bench/pong/alive", history=True)
            sub = s.declare_subscriber("bench/pong")
            pub = s.declare_publisher("bench/ping")
            alive.recv()
            time.sleep(0.2)
            rtt = []
            payload = b"x" * 256
            for _ in range(n):
                t0 = time.perf_counter()
                pub.put(payload)
                while sub.try_recv() is None:
                    pass
                rtt.append((time.perf_counter() - t0) * 1e3)
    finally:
        child.kill()
        child.wait()
    r = rtt[100:]
    return {"p50": float(np.percentile(r, 50)), "p99": float(np.percentile(r, 99))}


def pong(endpoint: str) -> None:
    from cosim.core import bus

    with bus.open_session(bus.BusConfig(connect=(endpoint,))) as s:
        pub = s.declare_publisher("bench/pong")
        s.declare_subscriber("bench/ping", lambda smp: pub.put(smp.payload))
        s.liveliness().declare_token("bench/pong/alive")
        time.sleep(3600)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--humans", default="0,10,100,500")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--network", default=None, help="default: unmarked-road-long if built in, else unmarked-road")
    ap.add_argument("--worker", choices=["sumo", "pong"])
    ap.add_argument("--scenario", type=Path)
    ap.add_argument("--endpoint")
    ap.add_argument("--json", type=Path, help="also write the results here")
    a = ap.parse_args()
    if a.worker == "sumo":
        print(json.dumps(sumo_alone(a.scenario, a.steps)))
        return 0
    if a.worker == "pong":
        pong(a.endpoint)
        return 0
    network = a.network or ("unmarked-road-long" if "unmarked-road-long" in networks.names() else "unmarked-road")
    counts = [int(x) for x in a.humans.split(",")]
    results = {"network": network, "steps": a.steps, "zenoh_pingpong_ms": zenoh_pingpong(), "rows": []}
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for n in counts:
            scen = scenario_file(tmp, network, n, a.steps)
            # each in its own process: libsumo is one global instance per process
            alone = json.loads(subprocess.run(
                [sys.executable, __file__, "--worker", "sumo", "--scenario", str(scen), "--steps", str(a.steps)],
                check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1])
            out = tmp / f"run-{n}"
            subprocess.run([sys.executable, "-m", "cosim", "run", str(scen), "--controller", "reference",
                            "--out", str(out), "--deadline-ms", "1000"], check=True, capture_output=True)
            s = json.loads((out / "summary.json").read_text())
            results["rows"].append({
                "humans_requested": n, "humans_on_road": alone["humans"], "sumo_alone_ms": alone,
                "step_ms": s["step_ms"], "sumo_step_ms": s["sumo_step_ms"], "overhead_ms": s["overhead_ms"],
                "bus_rtt_ms": s["bus_rtt_ms"], "decision_ms": s["avs"][0]["decision_ms"],
                "fallback_steps": s["fallback_steps"], "steps": s["steps"],
            })
    zp = results["zenoh_pingpong_ms"]
    print(f"network {network}, {a.steps} steps per row, 1 AV, reference controller; "
          f"zenoh ping-pong p50 {zp['p50']:.3f} ms, p99 {zp['p99']:.3f} ms")
    hdr = ("humans", "SUMO alone p50", "SUMO in loop p50", "full step p50", "full p99", "ctrl p50", "bus RTT p50",
           "overhead p50", "full-SUMO p50", "full/SUMO", "steps/s")
    print(" | ".join(hdr))
    for r in results["rows"]:
        full, alone = r["step_ms"]["p50"], r["sumo_alone_ms"]["p50"]
        print(" | ".join([
            f"{r['humans_on_road']}", f"{alone:.3f}", f"{r['sumo_step_ms']['p50']:.3f}", f"{full:.3f}",
            f"{r['step_ms']['p99']:.3f}", f"{r['decision_ms']['p50']:.3f}", f"{r['bus_rtt_ms']['p50']:.3f}",
            f"{r['overhead_ms']['p50']:.3f}", f"{full - alone:.3f}", f"{full / alone:.1f}", f"{1000 / full:.0f}",
        ]))
    if a.json:
        a.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
