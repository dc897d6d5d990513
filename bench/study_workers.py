"""`cosim study --workers 2` against `--workers 1` on one parking study, side by side in one run.

    python bench/study_workers.py --out /tmp/study-bench                # 40 episodes each way
    python bench/study_workers.py --seeds 10 --steps 60 --out /tmp/sb   # a quick look

Runs the same study (parking-6x4, one controller, seeds 1..N, a short time limit) into two fresh folders,
once with one episode at a time and once with two, and prints the wall-time ratio, whether every episode's
outcome and trajectories.csv are identical, how many episodes missed a deadline (fallback steps, after
which trajectories may differ), and the engine's per-episode overhead (Ray task submitted to `cosim run`
started).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

OUTCOME = ("reached", "time_to_goal_s", "collisions", "fallback_steps", "position_error_m", "heading_error_deg")


def study_file(folder: Path, controller: str, seeds: int, steps: int) -> Path:
    f = folder / "bench-workers.toml"
    f.write_text(f'name = "bench-workers"\nscenarios = ["parking-6x4"]\ncontrollers = ["{controller}"]\n'
                 f"seeds = {{ first = 1, count = {seeds} }}\n[episode]\nsteps = {steps}\ntimeout_s = 600\n"
                 "retries = 0\n")
    return f


def run(study: Path, out: Path, workers: int) -> float:
    shutil.rmtree(out, ignore_errors=True)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "cosim", "study", str(study), "--out", str(out), "--workers",
                    str(workers), "--no-progress"], check=True, env=env)
    return time.perf_counter() - t


def episodes(out: Path) -> dict[str, dict]:
    eps = {}
    for rec in sorted(out.glob("*/s*/study.json")):
        d = rec.parent
        s = json.loads((d / "summary.json").read_text())
        eps[f"{d.parent.name}/{d.name}"] = {
            "record": json.loads(rec.read_text()),
            "outcome": [[a["id"], *(a.get(k) for k in OUTCOME)] for a in s["avs"]] + [s["collisions"]],
            "fallback": s["fallback_steps"],
            "sha": hashlib.sha256((d / "trajectories.csv").read_bytes()).hexdigest(),
        }
    return eps


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=40)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--controller", default="reference")
    ap.add_argument("--out", type=Path, default=Path("/tmp/study-bench"))
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    study = study_file(args.out, args.controller, args.seeds, args.steps)
    t1 = run(study, args.out / "w1", 1)
    t2 = run(study, args.out / "w2", 2)
    a, b = episodes(args.out / "w1"), episodes(args.out / "w2")
    assert a.keys() == b.keys() and len(a) == args.seeds, "both runs must hold every episode"
    missed = sorted(k for k in a if a[k]["fallback"] or b[k]["fallback"])
    same_outcome = sum(a[k]["outcome"] == b[k]["outcome"] for k in a)
    same_traj = sum(a[k]["sha"] == b[k]["sha"] for k in a)
    differ_clean = sorted(k for k in a if a[k]["sha"] != b[k]["sha"] and k not in missed)
    over = [e["record"]["engine_overhead_s"] for run_ in (a, b) for e in run_.values()]
    inner = [e["record"].get("task_to_run_s") for run_ in (a, b) for e in run_.values()]
    inner = [x for x in inner if x is not None]
    print(f"episodes: {len(a)} ({args.controller}, parking-6x4, {args.steps} steps)")
    print(f"wall time: --workers 1 {t1:.1f} s, --workers 2 {t2:.1f} s, ratio {t2 / t1:.2f}")
    print(f"identical outcomes: {same_outcome}/{len(a)}; identical trajectories.csv: {same_traj}/{len(a)}")
    print(f"episodes with a missed deadline (fallback steps) in either run: {len(missed)} {' '.join(missed)}")
    print(f"trajectories differing without a missed deadline: {len(differ_clean)} {' '.join(differ_clean)}")
    print(f"engine overhead (task submitted to cosim run started): median {statistics.median(over):.2f} s, "
          f"max {max(over):.2f} s over {len(over)} episodes")
    if inner:
        print(f"task started to cosim run started: median {statistics.median(inner):.3f} s, max {max(inner):.3f} s")
    return 0 if not differ_clean else 1


if __name__ == "__main__":
    sys.exit(main())
