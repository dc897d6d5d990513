"""Junction scenes: a controller against SUMO's own driver in the AV's place, same seeds, side by side.

For each scene (and crossroads turn) and seed it runs ``cosim run`` with ``--controller CONTROLLER`` and
with ``--controller sumo`` and prints per run: the AV at its exit, contacts involving an AV, fallback
steps, decision p50, per junction the AV's wait, smallest PET and time through against the median
human's on the same movement (pooled over every run of the scene), and the humans' mean time through the
junction in both runs (their delay: the ratio). Then the totals per scene.

``--avs 3`` adds AVs on other approaches making other movements (``RoadGraph.spread_routes``: taken from
the network's fringe, not listed by hand); ``--steps T --all-steps`` makes every run T steps long, the
AVs gone after their exits, so the humans' time through the junction compares between the two runs.

    python bench/junctions.py --scenes crossroads:left crossroads:straight roundabout --seeds 1 2 3
    python bench/junctions.py --scenes t-junction:left --avs 3 --steps 900 --all-steps --seeds 1 2
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
from pathlib import Path

import networks
from cosim.scenario import parse, resolve, tomllib

SCENES = ("crossroads:left", "crossroads:straight", "crossroads:right", "t-junction:left", "t-junction:right",
          "roundabout", "merge", "town")  # fmt: skip
"""``<scene>[:<turn>]`` of the built-in ``unmarked-<scene>`` scenarios."""


def scenario_file(scene: str, out: Path, avs: int = 1) -> Path:
    """The built-in scenario of ``scene``, with its ``turn`` set when the scene names one, and ``avs`` AVs.

    AVs beyond the first enter on other approaches with other movements (``RoadGraph.spread_routes``).
    """
    name, _, turn = scene.partition(":")
    path = resolve(f"unmarked-{name}")
    if not turn and avs == 1:
        return path
    text = path.read_text()
    if turn:
        text, n = re.subn(r'^turn\s*=\s*"[a-z]+"', f'turn = "{turn}"', text, flags=re.M)
        if n == 0:  # the built-in takes its default turn
            text = text.replace("[network]\n", f'[network]\nturn = "{turn}"\n', 1)
    if avs > 1:
        scen = parse(tomllib.loads(text), str(path))
        net = networks.resolve(scen.network, str(path))
        for k, (a, b) in enumerate(net.graph.spread_routes(net.av_route, avs)[1:], start=1):
            text += f'\n[[av]]\nid = "av{k}"\ngoal = "exit"\nfrom = "{a}"\nto = "{b}"\n'
    f = out / f"{name}-{turn or 'own'}-{avs}av.toml"
    f.write_text(text)
    return f


def run(scen: Path, controller: str, seed: int, out: Path, steps: int | None, all_steps: bool = False) -> dict:
    """One ``cosim run``: its summary (``error`` set if the run failed)."""
    folder = out / f"{scen.stem}-{controller}-s{seed}"
    cmd = [sys.executable, "-m", "cosim", "run", str(scen), "--controller", controller, "--seed", str(seed),
           "--out", str(folder), "--force"]  # fmt: skip
    if steps:
        cmd += ["--steps", str(steps)]
    if all_steps:
        cmd += ["--all-steps"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    summary = folder / "summary.json"
    if not summary.exists():
        return {"error": r.stderr.strip().splitlines()[-1] if r.stderr.strip() else f"exit {r.returncode}"}
    return json.loads(summary.read_text())


def _f(v: float | None, fmt: str = "6.2f") -> str:
    width = int(fmt.split(".")[0] or 1)
    return format(v, fmt) if v is not None else " " * (width - 1) + "-"


def main() -> None:
    """Run the comparison and print it."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["crossroads:left", "crossroads:straight", "crossroads:right",
                                                     "roundabout"])  # fmt: skip
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--controller", default="aif")
    ap.add_argument("--steps", type=int, default=None, help="overrides the scenarios' time limit [steps]")
    ap.add_argument("--all-steps", action="store_true", help="every run --steps long (cosim run --all-steps)")
    ap.add_argument("--avs", type=int, default=1, help="AVs per run, on different approaches (default 1)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench-junctions"))
    ap.add_argument("--json", type=Path, default=None, help="also write every run's figures here")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for scene in a.scenes:
        scen = scenario_file(scene, a.out, a.avs)
        for seed in a.seeds:
            ctl = run(scen, a.controller, seed, a.out, a.steps, a.all_steps)
            base = run(scen, "sumo", seed, a.out, a.steps, a.all_steps)
            rows.append({"scene": scene, "seed": seed, "ctl": ctl, "sumo": base})
            print(f"{scene} seed {seed}: done", file=sys.stderr, flush=True)

    def key(j: dict) -> tuple:
        return j["junction"], j.get("from"), j.get("to")

    # the humans' time through per movement, pooled over every run of a scene (both controllers)
    pooled: dict[tuple, list[float]] = {}
    for r in rows:
        for s in (r["ctl"], r["sumo"]):
            for j in s.get("junctions", []):
                for m, t in j["human_time_by_movement_s"].items():
                    pooled.setdefault((r["scene"], key(j), m), []).append(t)
    print(f"{'scene':20} {'seed':>4} {'av':>4} {'exit':>4} {'cont':>4} {'fb':>4} {'dec50':>6} {'seg':>3} "
          f"{'move':>12} {'wait':>6} {'PET':>6} {'t_av':>6} {'t_hum':>6} {'ratio':>6} {'hum_' + a.controller:>8} "
          f"{'hum_sumo':>8} {'delay':>6}")  # fmt: skip
    out = []
    for r in rows:
        c, b = r["ctl"], r["sumo"]
        if "error" in c and "avs" not in c:
            print(f"{r['scene']:20} {r['seed']:4} run failed: {c['error']}")
            continue
        totals = {key(j): j for j in c.get("junctions", [])}
        base_j = {key(j): j for j in b.get("junctions", [])}
        for av in c["avs"]:
            for ja in av["junctions"]:
                jt = totals.get(key(ja), {})
                med = pooled.get((r["scene"], key(ja), ja["movement"]))
                t_h = statistics.median(med) if med else None
                ratio = ja["time_through_s"] / t_h if t_h and ja["time_through_s"] else None
                hc, hb = jt.get("human_time_mean_s"), base_j.get(key(ja), {}).get("human_time_mean_s")
                delay = hc / hb if hb and hc else None
                rec = {"scene": r["scene"], "seed": r["seed"], "av": av["id"], "reached": av["reached"],
                       "contacts": av["collisions"], "fallback_steps": av["fallback_steps"],
                       "decision_p50_ms": av["decision_ms"]["p50"], "segment": ja["segment"],
                       "junction": key(ja), "movement": ja["movement"], "waited_s": ja["waited_s"],
                       "min_pet_s": ja["min_pet_s"], "time_through_s": ja["time_through_s"],
                       "human_median_time_s": t_h, "ratio": ratio, "human_mean_ctl_s": hc,
                       "human_mean_sumo_s": hb, "delay_ratio": delay, "steps": c["steps"],
                       "sumo_steps": b.get("steps")}  # fmt: skip
                out.append(rec)
                print(f"{r['scene']:20} {r['seed']:4} {av['id']:>4} {'yes' if av['reached'] else 'no':>4} "
                      f"{av['collisions']:4} {av['fallback_steps']:4} {_f(av['decision_ms']['p50'])} "
                      f"{ja['segment']:3} {ja['movement'] or '-':>12} {_f(ja['waited_s'])} {_f(ja['min_pet_s'])} "
                      f"{_f(ja['time_through_s'])} {_f(t_h)} {_f(ratio)} {_f(hc, '8.2f')} {_f(hb, '8.2f')} "
                      f"{_f(delay)}")  # fmt: skip
    print()
    for scene in a.scenes:
        runs = [r for r in rows if r["scene"] == scene and "avs" in r["ctl"]]
        recs = [x for x in out if x["scene"] == scene]
        avs = [av for r in runs for av in r["ctl"]["avs"]]
        done = sum(av["reached"] for av in avs)
        contacts = sum(r["ctl"]["collisions"] for r in runs)
        ratios = [x["ratio"] for x in recs if x["ratio"] is not None]
        # one delay per run and junction segment (the AVs of a run share the humans)
        delays = list({(x["seed"], x["junction"]): x["delay_ratio"] for x in recs
                       if x["delay_ratio"] is not None}.values())  # fmt: skip
        dec = [av["decision_ms"]["p50"] for av in avs if av["decision_ms"]["p50"]]
        print(f"{scene}: {done}/{len(avs)} AVs at the exit in {len(runs)} runs, {contacts} AV contacts, "
              f"time through / median human's: median {_f(statistics.median(ratios) if ratios else None, '.2f')} "
              f"(max {_f(max(ratios) if ratios else None, '.2f')}), humans' junction time vs sumo: "
              f"median x{_f(statistics.median(delays) if delays else None, '.2f')}, "
              f"decision p50 median {_f(statistics.median(dec) if dec else None, '.1f')} ms")  # fmt: skip
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
