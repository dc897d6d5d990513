"""Render time against the run's own wall time: ``cosim render`` must be faster than the run it shows.

``python bench/render.py [--scenario NAME ...] [--controller C] [--steps N] [--fps F] [--ext mp4|gif]``
runs each scenario (``cosim run``, default 600 steps = 60 s of sim time), then renders it
(``cosim render``), both as subprocesses timed end to end, and prints one line per scenario: the run's
wall time (whole command, and the loop's ``summary.json`` ``wall_time_s``), the render's wall time
(whole command), the frames written and the ratio render / run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def timed(argv: list[str]) -> float:
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "cosim", *argv], capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(argv)}: exit {p.returncode}: {p.stderr.strip()[-500:]}")
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", action="append", default=None, help="default: parking-6x4 and unmarked-road")
    ap.add_argument("--controller", default="aif")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--fps", type=float, default=10.0)
    ap.add_argument("--ext", default="mp4", choices=["mp4", "gif"])
    a = ap.parse_args()
    print(f"{'scenario':22s} {'ctl':9s} {'steps':>5s} {'run s':>7s} {'loop s':>7s} {'render s':>8s} {'frames':>6s} "
          f"{'render/run':>10s}")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.scenario or ["parking-6x4", "unmarked-road"]:
            out = Path(tmp) / name
            run_s = timed(["run", name, "--controller", a.controller, "--seed", "1", "--steps", str(a.steps),
                           "--deadline-ms", "3000", "--out", str(out)])  # fmt: skip
            summary = json.loads((out / "summary.json").read_text())
            video = Path(tmp) / f"{name}.{a.ext}"
            render_s = timed(["render", str(out), "--out", str(video), "--fps", str(a.fps)])
            import imageio.v3 as iio

            frames = sum(1 for _ in iio.imiter(video))
            print(f"{name:22s} {a.controller:9s} {summary['steps']:5d} {run_s:7.1f} {summary['wall_time_s']:7.1f} "
                  f"{render_s:8.1f} {frames:6d} {render_s / run_s:10.2f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
