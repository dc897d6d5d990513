"""Fixed-seed runs of every built-in scenario with each controller, hashed: a refactor's acceptance check.

``python bench/golden.py record OUT.json`` runs them and writes the sha256 of each ``trajectories.csv``;
``python bench/golden.py check OUT.json`` runs them again and prints every run whose file differs (exit 1).
The deadline is generous so a busy machine never turns a late command into a fallback.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

CONTROLLERS = ("aif", "mpc", "reference", "sumo")
STEPS = 120
"""Steps per run: enough for every controller to drive, short enough for 32 runs in minutes."""


def scenarios() -> list[str]:
    from cosim.scenario import builtin_scenarios

    return sorted(builtin_scenarios())


def run_all(names: list[str], controllers: list[str]) -> dict[str, str]:
    hashes = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            for ctl in controllers:
                out = Path(tmp) / f"{name}-{ctl}"
                argv = [sys.executable, "-m", "cosim", "run", name, "--controller", ctl, "--seed", "1",
                        "--steps", str(STEPS), "--deadline-ms", "20000", "--out", str(out)]
                p = subprocess.run(argv, capture_output=True, text=True)
                key = f"{name}/{ctl}"
                if p.returncode != 0:
                    hashes[key] = f"exit {p.returncode}: {p.stderr.strip().splitlines()[-1:]}"
                else:
                    hashes[key] = hashlib.sha256((out / "trajectories.csv").read_bytes()).hexdigest()
                print(key, hashes[key][:16], flush=True)
    return hashes


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("mode", choices=("record", "check"))
    ap.add_argument("file", type=Path)
    ap.add_argument("--only", nargs="*", help="scenario names (default: every built-in)")
    ap.add_argument("--controllers", nargs="*", default=list(CONTROLLERS))
    a = ap.parse_args()
    hashes = run_all(a.only or scenarios(), a.controllers)
    if a.mode == "record":
        a.file.write_text(json.dumps(hashes, indent=1, sort_keys=True) + "\n")
        return 0
    want = json.loads(a.file.read_text())
    bad = [k for k, v in hashes.items() if want.get(k) != v]
    for k in bad:
        print(f"DIFFERS {k}: {want.get(k)} != {hashes[k]}")
    print(f"{len(hashes) - len(bad)}/{len(hashes)} identical")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
