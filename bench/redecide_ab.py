"""Decision time of two versions of the code on recorded runs, side by side: python bench/redecide_ab.py

    git worktree add --detach /tmp/before HEAD~3
    python bench/redecide_ab.py --before /tmp/before runs/parking/parking-10x6-aif-s7 runs/parking/parking-10x6-aif-s3

For every run folder and AV, ``cosim redecide`` re-makes the AV's recorded decisions in one process with the
code of ``--before`` and of ``--after`` (default: this checkout), in turn, ``--rounds`` times, so that the
machine's drift hits both alike. Prints the decisions' wall time p50 per version (the median over the
rounds of each ``re-made here`` p50), their ratio, and whether every decision was re-made identically
(``cosim redecide``'s own check against the recorded commands) by both. Real scenes of a run — the other
AVs' plans, the VFE monitor on — unlike the single made-up observation of ``bench/controller_latency.py``.
Each version is compiled once first (``controllers.registry.precompile``; ``controllers.base.precompile`` in
older versions) so that no run pays numba's compilation.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
_TIME = re.compile(r"re-made here ([0-9.]+) / ([0-9.]+) ms")
_SAME = re.compile(r"(\d+) decisions re-made, (\d+) identical")


def redecide(code: Path, run: Path, av: str) -> tuple[float, bool, int]:
    """p50 [ms] of ``av``'s decisions re-made with the code at ``code``, whether all were identical, how many."""
    env = {**os.environ, "PYTHONPATH": str(code)}
    r = subprocess.run([sys.executable, "-m", "cosim", "redecide", str(run), "--av", av], capture_output=True,
                       text=True, cwd=code, env=env)
    t, s = _TIME.search(r.stdout), _SAME.search(r.stdout)
    if r.returncode not in (0, 1) or t is None or s is None:
        raise SystemExit(f"redecide_ab: cosim redecide {run} --av {av} with {code} failed ({r.returncode}): "
                         f"{(r.stderr or r.stdout).strip()[-300:]}")
    return float(t.group(1)), s.group(1) == s.group(2), int(s.group(1))


_PRECOMPILE = ("try:\n from controllers.registry import precompile\n"
               "except ImportError:  # older versions\n from controllers.base import precompile\nprecompile()")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders written by cosim run")
    ap.add_argument("--before", type=Path, required=True, help="a checkout of the code to compare with")
    ap.add_argument("--after", type=Path, default=ROOT, help="the other checkout (default: this one)")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    versions = {"before": args.before.resolve(), "after": args.after.resolve()}
    for name, code in versions.items():
        if not (code / "cosim" / "redecide.py").is_file():
            raise SystemExit(f"redecide_ab: --{name} {code}: not a checkout of this project (no cosim/redecide.py)")
        subprocess.run([sys.executable, "-c", _PRECOMPILE], cwd=code,
                       env={**os.environ, "PYTHONPATH": str(code)}, check=True)
    ratios, all_same = [], True
    print(f"{'run':34s} {'AV':4s} {'decisions':>9s} {'before p50':>10s} {'after p50':>9s} {'ratio':>6s}  identical")
    for run in args.runs:
        avs = [a["id"] for a in json.loads((run / "summary.json").read_text())["avs"]]
        for av in avs:
            times: dict[str, list[float]] = {k: [] for k in versions}
            same, n = True, 0
            for _ in range(args.rounds):
                for name, code in versions.items():
                    ms, ok, n = redecide(code, run, av)
                    times[name].append(ms)
                    same &= ok
            b, a = (statistics.median(times[k]) for k in versions)
            ratios.append(a / b)
            all_same &= same
            print(f"{run.name:34s} {av:4s} {n:9d} {b:10.2f} {a:9.2f} {a / b:6.2f}  {'yes' if same else 'NO'}")
    print(f"median ratio after / before: {statistics.median(ratios):.2f} over {len(ratios)} AVs; "
          f"every decision identical in both: {'yes' if all_same else 'NO'}")
    return 0 if all_same else 1


if __name__ == "__main__":
    raise SystemExit(main())
