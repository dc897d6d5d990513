"""Road study of issue 5: AVs driving unmarked roads segment by segment in mixed human traffic.

    python bench/roads.py --seeds 20 --out runs/roads                         # the whole study (hours)
    python bench/roads.py --seeds 3 --controllers reference sumo --out runs/roads
    python bench/roads.py --seeds 1 --controllers aif --budget-min 20 --out runs/roads
    python bench/roads.py --report runs/roads                                 # table + plots from finished runs
    python bench/roads.py --report runs/roads --with docs/roads-runs.json     # ... and the runs recorded in docs

Cells: every built-in road except `unmarked-road-long` x total human demand 200 / 600 / 1200 veh/h x 1 or
3 AVs x controller (aif, reference, and sumo = SUMO's own driver in the AV's place, the baseline for the
hard-brake target). The demand is split over the scenario's flows (both directions, all types) in
proportion to the flows of the built-in scenario file. A 3-AV variant adds `av1`, `av2` (goal `exit`); the
simulator spaces AV i 20 m behind AV i-1 at the road's entry. Variants are written as TOML files into
`OUT/scenarios/`. Each run is one real `cosim run VARIANT --controller C --seed S` (libsumo, zenoh, one
controller process per AV), run one after another; seeds 1..N, seed-major (every cell gets seed 1 before
any gets seed 2). A run whose summary.json exists is not run again, so the command resumes.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROADS = ("unmarked-road", "unmarked-curve", "unmarked-bottleneck", "unmarked-two-way")
DEMANDS = (200, 600, 1200)
AV_COUNTS = (1, 3)
CONTROLLERS = ("aif", "reference", "sumo")
TARGET_COMPLETED = 0.95
TARGET_SPEED_RATIO = 0.80
STALL_SPEED = 0.5  # [m/s] below this an AV counts as standing


# ---------------------------------------------------------------------------------------------- variants


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(v)


def dump_toml(d: dict) -> str:
    """The small TOML subset scenario files use: scalars, inline tables, arrays of tables."""
    head, tables = [], []
    for k, v in d.items():
        if isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                tables.append(f"\n[[{k}]]")
                tables += [f"{ik} = {_toml_value(iv)}" for ik, iv in item.items()]
        else:
            head.append(f"{k} = {_toml_value(v)}")
    return "\n".join(head + tables) + "\n"


def variant(road: str, demand: float, n_av: int) -> dict:
    """The built-in scenario `road` with `n_av` AVs and its flows scaled to `demand` veh/h in total."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib

    from cosim.scenario import builtin_scenarios

    d = tomllib.loads(builtin_scenarios()[road].read_text())
    flows = d.get("flow", [])
    total = sum(f["vehs_per_hour"] for f in flows)
    if not flows or total <= 0:
        raise ValueError(f"{road}: no human flows to scale")
    d["flow"] = [{**f, "vehs_per_hour": round(demand * f["vehs_per_hour"] / total, 3)} for f in flows]
    d["av"] = [{"id": f"av{i}", "goal": "exit"} for i in range(n_av)]
    d["name"] = cell_name(road, demand, n_av)
    d["description"] = f"{road} with {n_av} AV(s) and {demand:g} veh/h human demand in total (bench/roads.py)"
    order = ["name", "description", "network", "seed", "step_length", "steps"]
    return {**{k: d[k] for k in order if k in d}, **{k: v for k, v in d.items() if k not in order}}


def write_variant(folder: Path, road: str, demand: float, n_av: int) -> Path:
    """Write the variant's TOML into `folder` (once) and return its path."""
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / f"{cell_name(road, demand, n_av)}.toml"
    text = dump_toml(variant(road, demand, n_av))
    if not p.exists() or p.read_text() != text:
        p.write_text(text)
    return p


def cell_name(road: str, demand: float, n_av: int) -> str:
    return f"{road}-d{int(demand)}-av{n_av}"


# ---------------------------------------------------------------------------------------------- running


def run_one(out: Path, road: str, demand: int, n_av: int, controller: str, seed: int,
            deadline_ms: float | None = None) -> tuple[dict | None, bool]:
    """Run one episode unless its summary exists; (summary or None, whether it was run now)."""
    d = out / "runs" / f"{cell_name(road, demand, n_av)}-{controller}-s{seed}"
    f = d / "summary.json"
    if f.exists():
        s = json.loads(f.read_text())
        if s.get("status", "interrupted" if s.get("interrupted") else "finished") == "finished":
            return s, False
        # an interrupted or failed run is not an episode: run it again
    scen = write_variant(out / "scenarios", road, demand, n_av)
    argv = [sys.executable, "-m", "cosim", "run", str(scen), "--controller", controller, "--seed", str(seed),
            "--out", str(d), *(["--force"] if d.exists() else [])]  # an unfinished earlier attempt is replaced
    if deadline_ms is not None:
        argv += ["--deadline-ms", str(deadline_ms)]
    r = subprocess.run(argv, capture_output=True, text=True)
    if d.exists():  # a run can write its summary and still end with an exception: keep the evidence
        (d / "runner.json").write_text(json.dumps({"argv": argv, "returncode": r.returncode,
                                                   "stderr_tail": r.stderr.strip()[-2000:]}, indent=1))
    if not f.exists():
        print(f"  {d.name}: exit {r.returncode}: {r.stderr.strip()[-300:]}", file=sys.stderr)
        return None, True
    return json.loads(f.read_text()), True


# ---------------------------------------------------------------------------------------------- collecting


def _events(run_dir: Path) -> list[dict]:
    f = run_dir / "events.jsonl"
    if not f.exists():
        return []
    return [json.loads(line) for line in f.read_text().splitlines() if line.strip()]


def _av_tracks(run_dir: Path) -> dict[str, np.ndarray]:
    """AV rows of trajectories.csv: id -> array of (step, x, y, h, speed)."""
    rows: dict[str, list] = {}
    with open(run_dir / "trajectories.csv", newline="") as fh:
        for r in csv.DictReader(fh):
            if r["kind"] == "av":
                rows.setdefault(r["id"], []).append(
                    (int(r["step"]), float(r["x"]), float(r["y"]), float(r["h"]), float(r["speed"])))
    return {k: np.array(v) for k, v in rows.items()}


def _other_kind(other: str, avs: set[str]) -> str:
    if other == "boundary":
        return "boundary"
    if other in avs:
        return "av"
    if other.startswith("parked"):
        return "parked"
    return "human"


def diagnose(run_dir: Path, summary: dict, road: str) -> dict:
    """Per AV: where it ended (road frame s, d, heading error), how long it stood, first collision."""
    import networks
    from cosim.core.frames import enu_to_road

    net = networks.get(road)
    ref = net.reference_line
    ev = _events(run_dir)
    avs = {a["id"] for a in summary.get("avs", [])}
    tracks = _av_tracks(run_dir) if (run_dir / "trajectories.csv").exists() else {}
    out = {}
    for a in summary.get("avs", []):
        i = a["id"]
        tr = tracks.get(i)
        first = next((e for e in ev if e["event"] == "collision" and e.get("av") == i), None)
        segs = [e for e in ev if e["event"] == "segment_completed" and e.get("av") == i]
        d: dict = {
            "first_collision": None if first is None else
            {"step": first["step"], "t": first["t"], "with": _other_kind(first["other"], avs)},
            "collision_kinds": sorted({_other_kind(e["other"], avs) for e in ev
                                       if e["event"] == "collision" and e.get("av") == i}),
            "last_segment_completed_t": segs[-1]["t"] if segs else None,
        }
        if tr is not None and len(tr):
            s, dd, dh = enu_to_road(ref, tr[-1, 1], tr[-1, 2], tr[-1, 3])
            seg = net.segments[min(a["segments_completed"], len(net.segments) - 1)]
            mid = (seg.extra.get("left", 0.0) + seg.extra.get("right", 0.0)) / 2 if seg.extra else None
            # first stand of 2 s or more: where (road s) and how far before the exit of the segment it is in
            standing = np.abs(tr[:, 4]) < STALL_SPEED
            run_len, first_stop = 0, None
            for j, st in enumerate(standing):
                run_len = run_len + 1 if st else 0
                if run_len == 20:
                    first_stop = j - 19
                    break
            if first_stop is not None:
                fs, _, _ = enu_to_road(ref, tr[first_stop, 1], tr[first_stop, 2], tr[first_stop, 3])
                sg = next((g for g in net.segments if g.s_start <= fs < g.s_end), net.segments[-1])
                d["first_stand"] = {"t": round(float(tr[first_stop, 0]) * 0.1, 1), "s_m": round(float(fs), 2),
                                    "segment": sg.index, "before_exit_m": round(float(sg.s_end - fs), 2)}
            else:
                d["first_stand"] = None
            d.update({
                "end_distance_to_exit_m": round(float(seg.s_end - s), 2),
                "end_s_m": round(float(s), 2),
                "end_d_m": round(float(dd), 2),
                "end_band_middle_d_m": None if mid is None else round(float(mid), 2),
                "end_heading_error_deg": round(math.degrees(float(dh)), 1),
                "end_speed_mps": round(float(tr[-1, 4]), 2),
                "standing_share": round(float(np.mean(np.abs(tr[:, 4]) < STALL_SPEED)), 3),
                "max_speed_mps": round(float(np.max(np.abs(tr[:, 4]))), 2),
            })
        out[i] = d
    return out


def collect(out: Path) -> list[dict]:
    """One record per finished run in `out/runs`."""
    recs = []
    for f in sorted((out / "runs").glob("*/summary.json")):
        s = json.loads(f.read_text())
        cfg = json.loads((f.parent / "config.json").read_text()) if (f.parent / "config.json").exists() else {}
        name = f.parent.name
        try:
            cell, controller, seed = name.rsplit("-", 2)
            road_d, n_av = cell.rsplit("-av", 1)
            road, demand = road_d.rsplit("-d", 1)
        except ValueError:
            continue
        if s.get("interrupted") or s.get("status", "finished") != "finished" or "avs" not in s:
            continue
        ev = _events(f.parent)
        avs = {a["id"] for a in s["avs"]}
        runner = json.loads((f.parent / "runner.json").read_text()) if (f.parent / "runner.json").exists() else {}
        # ended before the time limit with an AV still driving: the simulator stopped early (an exception
        # after which the summary was still written); such a run is not a complete episode
        truncated = s["steps"] < cfg.get("steps", s["steps"]) and not all(a["reached"] for a in s["avs"])
        kinds = [_other_kind(e["other"], avs) for e in ev if e["event"] == "collision"]
        rec = {
            "run": name, "road": road, "demand_vph": int(demand), "avs": int(n_av), "controller": controller,
            "seed": int(seed[1:]), "steps": s["steps"], "sim_time_s": s["sim_time_s"],
            "wall_time_s": s.get("wall_time_s"), "humans": s.get("humans"),
            "collisions": s["collisions"],
            "collisions_by_kind": {k: kinds.count(k) for k in sorted(set(kinds))},
            "all_segments": all(a["segments_completed"] == a["segments_total"] for a in s["avs"]),
            "segments_completed": s.get("segments_completed"), "segments_total": s.get("segments_total"),
            "av_speed_mps": s.get("av_speed_mps"), "human_speed_mps": s.get("human_speed_mps"),
            "human_hard_brakes": s.get("human_hard_brakes"), "min_ttc_s": s.get("min_ttc_s"),
            "min_lateral_clearance_m": s.get("min_lateral_clearance_m"),
            "fallback_steps": s.get("fallback_steps"),
            "truncated": truncated, "returncode": runner.get("returncode"),
            "demand_backlog_flows": sorted({e["flow"] for e in ev if e["event"] == "demand_backlog"}),
            "per_av": {a["id"]: {k: a.get(k) for k in ("reached", "segments_completed", "segments_total",
                                                        "av_speed_mps", "human_speed_mps", "min_ttc_s",
                                                        "min_lateral_clearance_m", "human_hard_brakes",
                                                        "collisions")} for a in s["avs"]},
            "scenario_file": cfg.get("scenario", {}).get("source") if isinstance(cfg.get("scenario"), dict) else None,
        }
        if (f.parent / "trajectories.csv").exists():
            for i, dg in diagnose(f.parent, s, road).items():
                rec["per_av"][i]["diagnosis"] = dg
        recs.append(rec)
    return recs


def _mean(xs: list) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def _cell(r: dict) -> tuple[str, int, int, str]:
    """A run record's cell: (road, demand, AV count, controller)."""
    return r["road"], r["demand_vph"], r["avs"], r["controller"]


def cells(recs: list[dict]) -> list[dict]:
    """Aggregate per (road, demand, AV count, controller)."""
    keys = sorted({_cell(r) for r in recs},
                  key=lambda k: (ROADS.index(k[0]) if k[0] in ROADS else 99, k[1], k[2], k[3]))
    rows = []
    for road, dem, n, c in keys:
        every = [r for r in recs if _cell(r) == (road, dem, n, c)]
        rs = [r for r in every if not r["truncated"]]
        if not rs:
            rows.append({"road": road, "demand_vph": dem, "avs": n, "controller": c, "runs": 0,
                         "truncated_runs": len(every), "seeds": sorted(r["seed"] for r in every),
                         "hard_brakes_per_run_truncated": _mean([r["human_hard_brakes"] for r in every]),
                         "collisions_truncated": sum(r["collisions"] for r in every)})
            continue
        av_v, hu_v = _mean([r["av_speed_mps"] for r in rs]), _mean([r["human_speed_mps"] for r in rs])
        paired = [(r["av_speed_mps"], r["human_speed_mps"]) for r in rs
                  if r["av_speed_mps"] is not None and r["human_speed_mps"] is not None]
        ttc = [r["min_ttc_s"] for r in rs if r["min_ttc_s"] is not None]
        lat = [r["min_lateral_clearance_m"] for r in rs if r["min_lateral_clearance_m"] is not None]
        rows.append({
            "road": road, "demand_vph": dem, "avs": n, "controller": c, "runs": len(rs),
            "truncated_runs": len(every) - len(rs),
            "seeds": sorted(r["seed"] for r in rs),
            "collisions": sum(r["collisions"] for r in rs),
            "runs_with_collision": sum(1 for r in rs if r["collisions"] > 0),
            "collisions_by_kind": {k: sum(r["collisions_by_kind"].get(k, 0) for r in rs)
                                   for k in sorted({k for r in rs for k in r["collisions_by_kind"]})},
            "all_segments_share": sum(r["all_segments"] for r in rs) / len(rs),
            "segments_completed_mean": _mean([r["segments_completed"] for r in rs]),
            "segments_total": rs[0]["segments_total"],
            "av_speed_mps": av_v, "human_speed_mps": hu_v,
            "speed_ratio": (float(np.mean([a for a, _ in paired]) / np.mean([h for _, h in paired]))
                            if paired else None),
            "hard_brakes_per_run": _mean([r["human_hard_brakes"] for r in rs]),
            "min_ttc_s": min(ttc) if ttc else None, "median_min_ttc_s": float(np.median(ttc)) if ttc else None,
            "min_lateral_clearance_m": min(lat) if lat else None,
            "median_min_lateral_clearance_m": float(np.median(lat)) if lat else None,
            "runs_with_backlog": sum(1 for r in rs if r["demand_backlog_flows"]),
            "runs_with_fallback": sum(1 for r in rs if r["fallback_steps"]),
        })
    return rows


# ---------------------------------------------------------------------------------------------- report


def _f(x: float | None, fmt: str = "{:.1f}") -> str:
    return "—" if x is None else fmt.format(x)


def _baseline(rows: list[dict]) -> dict:
    """(road, demand, AVs) -> (sumo hard brakes per run, exact?). Runs that ended early give a lower bound."""
    out = {}
    for r in rows:
        if r["controller"] != "sumo":
            continue
        k = (r["road"], r["demand_vph"], r["avs"])
        if r["runs"]:
            out[k] = (r["hard_brakes_per_run"], True)
        elif r.get("hard_brakes_per_run_truncated") is not None:
            out[k] = (r["hard_brakes_per_run_truncated"], False)
    return out


def markdown(rows: list[dict]) -> str:
    base = _baseline(rows)
    lines = ["| road | veh/h | AVs | controller | runs | AV collisions (runs) | all segments | AV / human speed [m/s] "
             "| ratio | hard brakes / run (sumo) | min TTC [s] (median) | min lat. clearance [m] (median) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        if not r["runs"]:
            lines.append(f"| {r['road']} | {r['demand_vph']} | {r['avs']} | {r['controller']} | 0 "
                         f"({r['truncated_runs']} ended early) | — | — | — | — | — | — | — |")
            continue
        b = base.get((r["road"], r["demand_vph"], r["avs"]))
        bh = "—" if b is None else ("" if b[1] else "≥ ") + _f(b[0], "{:.2f}")
        kinds = ", ".join(f"{k} {v}" for k, v in r["collisions_by_kind"].items())
        lines.append(
            f"| {r['road']} | {r['demand_vph']} | {r['avs']} | {r['controller']} | {r['runs']}"
            f"{' (+' + str(r['truncated_runs']) + ' ended early)' if r['truncated_runs'] else ''} "
            f"| {r['collisions']} ({r['runs_with_collision']}){' ' + kinds if kinds else ''} "
            f"| {100 * r['all_segments_share']:.0f} % | {_f(r['av_speed_mps'])} / {_f(r['human_speed_mps'])} "
            f"| {_f(r['speed_ratio'], '{:.2f}')} | {_f(r['hard_brakes_per_run'], '{:.2f}')} ({bh}) "
            f"| {_f(r['min_ttc_s'], '{:.2f}')} ({_f(r['median_min_ttc_s'], '{:.2f}')}) "
            f"| {_f(r['min_lateral_clearance_m'], '{:.2f}')} ({_f(r['median_min_lateral_clearance_m'], '{:.2f}')}) |")
    return "\n".join(lines)


def targets(rows: list[dict]) -> dict:
    """Per controller: each issue-5 target, met or not, with the numbers behind it."""
    base = _baseline(rows)
    out = {}
    for c in sorted({r["controller"] for r in rows}):
        rs = [r for r in rows if r["controller"] == c and r["runs"]]
        n = sum(r["runs"] for r in rs)
        comp = [r for r in rs if r["all_segments_share"] < TARGET_COMPLETED]
        slow = [r for r in rs if r["speed_ratio"] is not None and r["speed_ratio"] < TARGET_SPEED_RATIO]
        worse, unknown = [], []
        if c != "sumo":
            for r in rs:
                b = base.get((r["road"], r["demand_vph"], r["avs"]))
                if b is None or b[0] is None:
                    unknown.append(r)
                elif r["hard_brakes_per_run"] > b[0]:
                    (worse if b[1] else unknown).append(r)  # above a lower bound: undecided
        out[c] = {
            "runs": n, "cells": len(rs),
            "collisions": sum(r["collisions"] for r in rs),
            "cells_below_completion_target": [f"{r['road']} {r['demand_vph']} {r['avs']}" for r in comp],
            "all_segments_share_overall": sum(r["all_segments_share"] * r["runs"] for r in rs) / n if n else None,
            "cells_below_speed_target": [f"{r['road']} {r['demand_vph']} {r['avs']} ({r['speed_ratio']:.2f})"
                                         for r in slow],
            "cells_with_speed_ratio": sum(1 for r in rs if r["speed_ratio"] is not None),
            "cells_more_hard_brakes_than_sumo": [f"{r['road']} {r['demand_vph']} {r['avs']}" for r in worse],
            "cells_hard_brakes_undecided": [f"{r['road']} {r['demand_vph']} {r['avs']}" for r in unknown],
        }
    return out


def plots(rows: list[dict], recs: list[dict], img: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img.mkdir(parents=True, exist_ok=True)
    roads = [r for r in ROADS if any(x["road"] == r for x in rows)]
    colours = {"aif": "tab:red", "reference": "tab:blue", "sumo": "tab:green"}
    paths = []
    fig, axes = plt.subplots(1, len(roads), figsize=(4 * len(roads), 3.6), sharey=True, squeeze=False)
    for ax, road in zip(axes[0], roads, strict=False):
        for c in colours:
            for n, ls in ((1, "-"), (3, "--")):
                pts = sorted((r["demand_vph"], r["av_speed_mps"]) for r in rows
                             if r["road"] == road and r["controller"] == c and r["avs"] == n
                             and r.get("av_speed_mps") is not None)
                if pts:
                    ax.plot(*zip(*pts, strict=True), ls, marker="o", color=colours[c], label=f"AV {c}, {n} AV")
        for c in colours:  # the humans on the AV's stretch, in the runs of that controller
            for n, ls in ((1, ":"), (3, "-.")):
                pts = sorted((r["demand_vph"], r["human_speed_mps"]) for r in rows
                             if r["road"] == road and r["controller"] == c and r["avs"] == n
                             and r.get("human_speed_mps") is not None)
                if pts:
                    ax.plot(*zip(*pts, strict=True), ls, marker="s", color=colours[c], alpha=0.5, markersize=4,
                            label=f"humans near the AV, {c}, {n} AV")
        ax.set_title(road)
        ax.set_xlabel("human demand [veh/h]")
        ax.set_xticks(DEMANDS)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("mean speed [m/s]")
    axes[0][-1].legend(fontsize=6, loc="lower left")
    fig.tight_layout()
    p = img / "roads-speed-demand.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, axes = plt.subplots(1, len(roads), figsize=(4 * len(roads), 3.2), sharey=True, squeeze=False)
    bins = np.linspace(0, 3, 31)
    for ax, road in zip(axes[0], roads, strict=False):
        for c in colours:
            v = [a["min_lateral_clearance_m"] for r in recs if r["road"] == road and r["controller"] == c
                 and not r["truncated"] for a in r["per_av"].values() if a["min_lateral_clearance_m"] is not None]
            if v:
                ax.hist(np.clip(v, 0, 3), bins=bins, histtype="step", color=colours[c], label=f"{c} (n={len(v)})")
        ax.set_title(road)
        ax.set_xlabel("min lateral clearance per AV and run [m] (clipped at 3)")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("AV-runs")
    fig.tight_layout()
    p = img / "roads-clearance.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def aif_diagnosis(recs: list[dict], controller: str = "aif") -> dict:
    """Where a controller's AVs end: segments done, road-frame pose at the end, standing time, first collision."""
    av = [(r, i, a) for r in recs if r["controller"] == controller and not r["truncated"]
          for i, a in r["per_av"].items()]
    if not av:
        return {}
    dg = [a["diagnosis"] for _, _, a in av if "diagnosis" in a]
    firsts = [d["first_collision"] for d in dg if d["first_collision"]]
    return {
        "av_runs": len(av),
        "segments_completed": {str(k): sum(1 for _, _, a in av if a["segments_completed"] == k)
                               for k in sorted({a["segments_completed"] for _, _, a in av})},
        "reached": sum(1 for _, _, a in av if a["reached"]),
        "end_s_m_median": _median([d.get("end_s_m") for d in dg]),
        "end_distance_to_exit_m_median": _median([d.get("end_distance_to_exit_m") for d in dg]),
        "end_distance_to_exit_m_quartiles": _quartiles([d.get("end_distance_to_exit_m") for d in dg]),
        "with_first_stand": sum(1 for d in dg if d.get("first_stand")),
        "first_stand_before_exit_m_median": _median([d["first_stand"]["before_exit_m"] for d in dg
                                                     if d.get("first_stand")]),
        "first_stand_before_exit_m_quartiles": _quartiles([d["first_stand"]["before_exit_m"] for d in dg
                                                          if d.get("first_stand")]),
        "first_stand_segment": {str(k): sum(1 for d in dg if d.get("first_stand") and d["first_stand"]["segment"] == k)
                                for k in sorted({d["first_stand"]["segment"] for d in dg if d.get("first_stand")})},
        "end_s_m_max": max((d["end_s_m"] for d in dg if "end_s_m" in d), default=None),
        "end_heading_error_deg_median_abs": _median([abs(d["end_heading_error_deg"]) for d in dg
                                                    if "end_heading_error_deg" in d]),
        "end_speed_mps_median": _median([d.get("end_speed_mps") for d in dg]),
        "standing_share_median": _median([d.get("standing_share") for d in dg]),
        "max_speed_mps_median": _median([d.get("max_speed_mps") for d in dg]),
        "av_speed_mps_mean": _mean([a["av_speed_mps"] for _, _, a in av]),
        "with_collision": sum(1 for d in dg if d["first_collision"]),
        "first_collision_with": {k: sum(1 for f in firsts if f["with"] == k)
                                 for k in sorted({f["with"] for f in firsts})},
        "first_collision_t_median": _median([f["t"] for f in firsts]),
    }


def _quartiles(xs: list) -> list[float] | None:
    xs = [x for x in xs if x is not None]
    return [round(float(q), 2) for q in np.percentile(xs, [25, 50, 75])] if xs else None


def _median(xs: list) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if xs else None


# what a run did, as opposed to how long it took or where its files were: a run made again from the same
# seed must give these again (same seed, same result)
BEHAVIOUR = ("steps", "humans", "collisions", "collisions_by_kind", "segments_completed", "segments_total",
             "av_speed_mps", "human_speed_mps", "human_hard_brakes", "min_ttc_s", "min_lateral_clearance_m",
             "truncated")


def merge(recs: list[dict], earlier: list[dict]) -> tuple[list[dict], dict]:
    """The run folders' records beside records of an earlier report (its roads.json "runs").

    A run in both is taken from its folder and its behaviour compared with the earlier record: the study's
    runs are deterministic, so a difference means the code changed since the record (the report warns:
    such sets should not be mixed)."""
    mine = {r["run"]: r for r in recs}
    earlier = list({r["run"]: r for r in reversed(earlier)}.values())  # a run in two reports: the first one's
    same, differ = [], []
    for r in earlier:
        if r["run"] not in mine:
            continue
        diff = [k for k in BEHAVIOUR if mine[r["run"]].get(k) != r.get(k)]
        if diff:
            differ.append(f"{r['run']} ({', '.join(diff)})")
        else:
            same.append(r["run"])
    merged = list(recs) + [r for r in earlier if r["run"] not in mine]
    merged.sort(key=lambda r: r["run"])
    return merged, {"from_run_folders": len(recs), "from_earlier_reports": len(merged) - len(recs),
                    "made_again_identical": len(same), "made_again_differing": differ}


def complete_seeds(recs: list[dict]) -> tuple[list[dict], list[int], list[int]]:
    """Only the seeds that have a run in every (road, demand, AVs, controller) cell present.

    A seed half done would weigh some cells with one more run than others; the study compares cells, so
    it reports over the same seeds in each. Returns (records kept, seeds kept, seeds left out)."""
    keys = {_cell(r) for r in recs}
    have: dict[int, set] = {}
    for r in recs:
        have.setdefault(r["seed"], set()).add(_cell(r))
    kept = sorted(s for s, k in have.items() if k == keys)
    out = sorted(set(have) - set(kept))
    return [r for r in recs if r["seed"] in kept], kept, out


def load_earlier(f: Path) -> list[dict]:
    """The run records of an earlier report; a file that is not one is a user mistake (ValueError, named)."""
    try:
        runs = json.loads(Path(f).read_text())["runs"]
        if not all(isinstance(r, dict) and {"run", "seed", "controller"} <= r.keys() for r in runs):
            raise ValueError("a run record without run / seed / controller")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"--with {f}: {e!r}; expected the roads.json of an earlier `bench/roads.py --report` "
                         f"(or docs/roads-runs.json), with a list \"runs\" of run records") from None
    return runs


def report(out: Path, img: Path | None, earlier: dict[str, list[dict]] | None = None) -> dict:
    """Table, targets, plots and roads.json over the runs in `out/runs` and the `earlier` reports' records."""
    recs = collect(out)
    sources = {}
    if earlier:
        recs, sources = merge(recs, [r for rs in earlier.values() for r in rs])
        sources["earlier_reports"] = list(earlier)
        if sources["made_again_differing"]:
            print(f"warning: {len(sources['made_again_differing'])} run(s) made again differ from the earlier "
                  f"report's record: {' '.join(sources['made_again_differing'])}", file=sys.stderr)
    recs, kept, left = complete_seeds(recs)
    sources.update(seeds=kept, seeds_left_out=left)
    if left:
        print(f"note: seeds {left} are not complete in every cell and are left out", file=sys.stderr)
    rows = cells(recs)
    res = {"sources": sources, "runs": recs, "cells": rows, "targets": targets(rows),
           "diagnosis": {c: aif_diagnosis(recs, c) for c in CONTROLLERS}}
    (out / "roads.json").write_text(json.dumps(res, indent=1))
    (out / "roads.md").write_text(markdown(rows) + "\n")
    if img is not None and rows:
        for p in plots(rows, recs, img):
            print(f"wrote {p}")
    print(markdown(rows))
    print(json.dumps({"targets": res["targets"], "diagnosis": res["diagnosis"]}, indent=1))
    late = sorted(r["run"] for r in recs if r["fallback_steps"])
    if late:
        # a fallback step is the simulator's braking command in place of a late one: at the study's long
        # deadline only a starved machine causes it, and the run then measures the machine, not the controller
        print(f"warning: {len(late)} run(s) with fallback steps (a command missed the deadline); delete their "
              f"folders and run the study again to re-make them: {' '.join(late)}", file=sys.stderr)
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=20, help="seeds per cell (1..N)")
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--roads", nargs="+", default=list(ROADS))
    ap.add_argument("--demands", nargs="+", type=int, default=list(DEMANDS))
    ap.add_argument("--av-counts", nargs="+", type=int, default=list(AV_COUNTS))
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS))
    ap.add_argument("--budget-min", type=float, default=None, help="stop starting new runs after this [min]")
    ap.add_argument("--deadline-ms", type=float, default=None,
                    help="passed to cosim run (default: its own); the study measures behaviour, not latency")
    ap.add_argument("--out", type=Path, default=Path("runs/roads"))
    ap.add_argument("--img", type=Path, default=None, help="plots go here (roads-*.png; default: OUT/img)")
    ap.add_argument("--report", type=Path, default=None, help="only summarise the runs in this folder")
    ap.add_argument("--with", dest="earlier", type=Path, nargs="+", default=[], metavar="ROADS_JSON",
                    help="with --report: also the runs recorded in these earlier reports (roads.json, or the "
                         "committed docs/roads-runs.json); a run also in the folder is taken from the folder "
                         "and compared")
    args = ap.parse_args(argv)
    if args.earlier and args.report is None:
        ap.error("--with goes with --report")
    try:
        earlier = {str(f): load_earlier(f) for f in args.earlier}
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = args.report or args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.report is None:
        t0 = time.monotonic()
        stop = False
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            for road in args.roads:
                for dem in args.demands:
                    for n in args.av_counts:
                        for c in args.controllers:
                            if args.budget_min is not None and time.monotonic() - t0 > 60 * args.budget_min:
                                stop = True
                                break
                            t1 = time.monotonic()
                            s, ran = run_one(out, road, dem, n, c, seed, args.deadline_ms)
                            if s is not None and ran:
                                print(f"{cell_name(road, dem, n)} {c} s{seed}: segments {s.get('segments_completed')}"
                                      f"/{s.get('segments_total')} collisions {s['collisions']} "
                                      f"v {s.get('av_speed_mps')} vs {s.get('human_speed_mps')} "
                                      f"({time.monotonic() - t1:.0f} s)", flush=True)
                        if stop:
                            break
                    if stop:
                        break
                if stop:
                    break
            if stop:
                print(f"budget of {args.budget_min} min used; stopped before seed {seed} was complete", flush=True)
                break
    report(out, args.img or out / "img", earlier)
    return 0


if __name__ == "__main__":
    sys.exit(main())
