"""Parking experiments of issue 4 (paper Fig. 8-10): seeded `cosim run` episodes per scenario and controller.

    python bench/parking.py --episodes 100 --out runs/parking            # all of them (hours on 2 cores)
    python bench/parking.py --episodes 20 --controllers aif mpc --out runs/parking
    python bench/parking.py --report runs/parking                         # table from finished runs only

Each episode is one real `cosim run SCENARIO --controller C --seed S` (libsumo, zenoh, one controller
process per AV), run one after another (the machine has 2 cores). Seeds 1..N; the scenario seed draws
the random starts (positions, headings, speeds in the aisle, Fig. 8), so every controller sees the same
starts. A finished episode (its summary.json exists) is not run again, so the command resumes.

Success of an AV (cosim/run/goals.py): before the time limit, centre within 0.75 m of its spot's
centre, heading within 15 deg of the spot axis either way, speed at most 0.5 m/s.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SCENARIOS = ("parking-6x4", "parking-10x6")
CONTROLLERS = ("aif", "mpc", "reference")


def run_episode(out: Path, scenario: str, controller: str, seed: int, deadline_ms: int | None) -> dict | None:
    """Run one episode (unless its summary exists); its summary, or None if the run failed."""
    d = out / f"{scenario}-{controller}-s{seed}"
    f = d / "summary.json"
    if not f.exists():
        argv = [sys.executable, "-m", "cosim", "run", scenario, "--controller", controller, "--seed", str(seed),
                "--out", str(d), *(["--force"] if d.exists() else [])]  # a run that never finished is replaced
        if deadline_ms is not None:
            argv += ["--deadline-ms", str(deadline_ms)]
        r = subprocess.run(argv, capture_output=True, text=True)
        if r.returncode != 0 or not f.exists():
            print(f"  {d.name}: exit {r.returncode}: {r.stderr.strip()[-300:]}", file=sys.stderr)
            return None
    return json.loads(f.read_text())


def training_cost(controller: str) -> str:
    """The learned model's training cost (the AIF predictor's checkpoint), or none."""
    if controller != "aif":
        return "none (no learned model)"
    try:
        import torch

        from controllers.predictor import DEFAULT_MODEL

        info = torch.load(DEFAULT_MODEL, weights_only=False, map_location="cpu")["info"]
        t = info["train_seconds"]
        n = info["n_train"]
        ep = info["train_config"]["epochs"]
        return f"{t:.0f} s CPU training ({n} transitions x {ep} epochs, {info['train_config']['threads']} threads)"
    except Exception as e:  # the table is still useful without it
        return f"unknown ({e!r})"


def summarise(out: Path, scenario: str, controller: str) -> dict | None:
    """Aggregate every finished episode of one (scenario, controller)."""
    runs = sorted(out.glob(f"{scenario}-{controller}-s*/summary.json"))
    sums = [json.loads(f.read_text()) for f in runs]
    sums = [s for s in sums if not s.get("interrupted") and s.get("status", "finished") == "finished" and "avs" in s]
    if not sums:
        return None
    ids = [a["id"] for a in sums[0]["avs"]]
    per_av = {}
    for i in ids:
        avs = [next(a for a in s["avs"] if a["id"] == i) for s in sums]
        reached = [a for a in avs if a["reached"]]
        p50 = [a["decision_ms"]["p50"] for a in avs if a.get("decision_ms") and a["decision_ms"]["p50"] is not None]
        p99 = [a["decision_ms"]["p99"] for a in avs if a.get("decision_ms") and a["decision_ms"]["p99"] is not None]
        per_av[i] = {
            "success": len(reached) / len(avs),
            "reached": len(reached),
            "median_time_to_park_s": float(np.median([a["time_to_goal_s"] for a in reached])) if reached else None,
            "decision_p50_ms": float(np.median(p50)) if p50 else None,
            "decision_p99_ms": float(np.median(p99)) if p99 else None,
            "decision_p99_max_ms": float(np.max(p99)) if p99 else None,
        }
    times = [a["time_to_goal_s"] for s in sums for a in s["avs"] if a["reached"]]
    return {
        "scenario": scenario,
        "controller": controller,
        "episodes": len(sums),
        "seeds": [s["seed"] for s in sums],
        "episodes_with_collision": sum(1 for s in sums if s["collisions"] > 0),
        "all_parked": sum(1 for s in sums if all(a["reached"] for a in s["avs"])),
        "fallback_steps": sum(s["fallback_steps"] for s in sums),
        "median_time_to_park_s": float(np.median(times)) if times else None,
        "per_av": per_av,
        "training": training_cost(controller),
    }


def _f(x: float | None, fmt: str = "{:.1f}") -> str:
    return "—" if x is None else fmt.format(x)


def markdown(rows: list[dict]) -> str:
    """The results table (one row per scenario and controller)."""
    lines = ["| scenario | controller | episodes | success per AV | episodes with a collision | all AVs parked "
             "| median time to park [s] | decision p50 / p99 per AV [ms] | fallback steps | training cost |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        n = r["episodes"]
        succ = ", ".join(f"{i} {100 * a['success']:.0f} %" for i, a in r["per_av"].items())
        lat = ", ".join(f"{i} {_f(a['decision_p50_ms'])} / {_f(a['decision_p99_ms'])}" for i, a in r["per_av"].items())
        lines.append(f"| {r['scenario']} | {r['controller']} | {n} | {succ} | {r['episodes_with_collision']} "
                     f"({100 * r['episodes_with_collision'] / n:.0f} %) | {r['all_parked']} "
                     f"| {_f(r['median_time_to_park_s'])} | {lat} | {r['fallback_steps']} | {r['training']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=100, help="seeded episodes per scenario and controller")
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS))
    ap.add_argument("--deadline-ms", type=int, default=None, help="passed to cosim run (default: its own)")
    ap.add_argument("--out", type=Path, default=Path("runs/parking"))
    ap.add_argument("--report", type=Path, default=None, help="only summarise the runs in this folder")
    args = ap.parse_args(argv)
    out = args.report or args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.report is None:
        # seed by seed (every scenario and controller per seed): a run stopped early is still balanced
        t0 = time.perf_counter()
        for seed in range(args.first_seed, args.first_seed + args.episodes):
            for scenario in args.scenarios:
                for controller in args.controllers:
                    s = run_episode(out, scenario, controller, seed, args.deadline_ms)
                    if s is not None:
                        ok = "".join("P" if a["reached"] else "." for a in s["avs"])
                        print(f"{scenario} {controller} seed {seed}: {ok} collisions {s['collisions']} "
                              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    rows = [r for sc in args.scenarios for c in args.controllers if (r := summarise(out, sc, c)) is not None]
    (out / "results.json").write_text(json.dumps(rows, indent=1))
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
