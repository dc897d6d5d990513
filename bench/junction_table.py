"""Pool ``bench/junctions.py --json`` files into one markdown table: one row per scene and AV count.

    python bench/junction_table.py /tmp/junc/av1-1-2.json /tmp/junc/av1-3-4.json /tmp/junc/av3.json

Per row: runs (seeds), AVs at their exit, contacts involving an AV, fallback steps, the largest wait, the
smallest PET, the AV's time through over the median human's on its movement (median and largest), the
humans' mean time through the junction against the same-seed ``sumo`` run (median over runs and
junctions), and the median decision p50.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def _fmt(v: float | None, spec: str = ".2f") -> str:
    return "–" if v is None else format(v, spec)


def table(records: list[dict]) -> list[str]:
    """Markdown rows of the pooled records (one per run, AV and junction)."""
    cells: dict[tuple[str, int], list[dict]] = {}
    for r in records:
        n = len({x["av"] for x in records if x["scene"] == r["scene"] and x["seed"] == r["seed"]
                 and x.get("file") == r.get("file")})  # fmt: skip
        cells.setdefault((r["scene"], n), []).append(r)
    out = ["| scene | AVs | seeds | at exit | AV contacts | fallback steps | max wait [s] | min PET [s] "
           "| time ratio median (max) | humans vs sumo median | decision p50 [ms] |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for (scene, n), recs in sorted(cells.items()):
        per_av = {(r.get("file"), r["seed"], r["av"]): r for r in recs}.values()
        seeds = sorted({r["seed"] for r in recs})
        ratios = [r["ratio"] for r in recs if r["ratio"] is not None]
        delays = list({(r.get("file"), r["seed"], str(r["junction"])): r["delay_ratio"] for r in recs
                       if r["delay_ratio"] is not None}.values())  # fmt: skip
        pets = [r["min_pet_s"] for r in recs if r["min_pet_s"] is not None]
        dec = [a["decision_p50_ms"] for a in per_av if a["decision_p50_ms"]]
        out.append(
            f"| {scene} | {n} | {len(seeds)} | {sum(a['reached'] for a in per_av)}/{len(per_av)} "
            f"| {sum(a['contacts'] for a in per_av)} | {sum(a['fallback_steps'] for a in per_av)} "
            f"| {_fmt(max((r['waited_s'] for r in recs), default=None), '.1f')} "
            f"| {_fmt(min(pets, default=None), '.1f')} "
            f"| {_fmt(statistics.median(ratios) if ratios else None)} ({_fmt(max(ratios, default=None))}) "
            f"| {_fmt(statistics.median(delays) if delays else None)} ({len(delays)}) "
            f"| {_fmt(statistics.median(dec) if dec else None, '.0f')} |"
        )
    return out


def main() -> None:
    """Print the pooled table of the given files."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+", type=Path)
    a = ap.parse_args()
    records = []
    for f in a.files:
        records += [{**r, "file": str(f)} for r in json.loads(f.read_text())]
    print("\n".join(table(records)))


if __name__ == "__main__":
    main()
