"""A study's results: each episode's record and the table of all of them.

Each episode folder holds the engine's ``study.json`` record; ``episodes.parquet`` (one row per AV per
episode) is rewritten atomically as episodes finish.
"""

from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path
from typing import Any

from cosim.study.spec import Episode

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

RECORD = "study.json"
"""The engine's record of an episode, beside the run's files."""
TABLE = "episodes.parquet"

AV_FIELDS = ("reached", "time_to_goal_s", "collisions", "fallback_steps", "segments_completed", "segments_total",
             "av_speed_mps", "human_speed_mps", "min_ttc_s", "min_lateral_clearance_m", "human_hard_brakes",
             "min_clearance_m", "position_error_m", "heading_error_deg")
"""Per-AV summary fields copied into the table as they are (further scalar fields are copied too)."""
_SKIP = {"id", "goal", "decision_ms", "controller_pid"}
CONTACT_KINDS = ("vehicle", "av", "boundary")
"""Kinds of an AV's contacts (``collision`` events): a human or parked vehicle, another AV, the boundary."""
JUNCTION_FIELDS = ("segment", "junction", "from", "to", "movement", "waited_s", "min_pet_s", "pet_with",
                   "time_through_s", "human_median_time_s", "humans_same_movement")
"""Fields of an AV's junction passage (its summary's ``junctions`` entries), kept in the ``junctions`` column."""
EPISODE_JUNCTION_FIELDS = ("segment", "junction", "from", "to", "humans_through", "human_time_mean_s",
                           "human_time_median_s")
"""Fields of an episode's junction totals (summary.json ``junctions``), kept in ``episode_junctions``."""


def complete_summary(folder: Path) -> dict | None:
    """The run's summary if it is complete (an episode that ran to its end), else None."""
    try:
        s = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(s, dict) or s.get("interrupted") or not isinstance(s.get("avs"), list):
        return None
    return s


def read_record(folder: Path) -> dict | None:
    """The engine's record of an episode folder, or None."""
    try:
        r = json.loads((folder / RECORD).read_text())
    except (OSError, ValueError):
        return None
    return r if isinstance(r, dict) else None


def finished(folder: Path) -> bool:
    """An episode that needs no run: recorded ok by the engine and its summary complete."""
    r = read_record(folder)
    return r is not None and r.get("status") == "ok" and complete_summary(folder) is not None


def controller_errors(folder: Path, av: str) -> int:
    """How often the AV's controller raised (its process kept serving; the simulator fell back)."""
    f = folder / f"controller-{av}.log"
    try:
        text = f.read_text(errors="replace")
    except OSError:
        return 0
    return len(re.findall(rf" failed on {re.escape(av)} step \d+", text))


def failure(folder: Path, result: dict) -> str | None:
    """Why an attempt failed, or None: an exit code, a timeout, no complete summary, a controller that raised."""
    if result.get("timed_out"):
        return f"timed out (stopped after the episode timeout); {_tail(result)}"
    if result.get("returncode") != 0:
        return f"cosim run exited with {result.get('returncode')}: {_tail(result)}"
    s = complete_summary(folder)
    if s is None:
        return f"no complete summary.json: {_tail(result)}"
    raised = {a["id"]: n for a in s["avs"] if (n := controller_errors(folder, a["id"]))}
    if raised:
        first = next(iter(raised))
        line = next((ln for ln in (folder / f"controller-{first}.log").read_text(errors="replace").splitlines()
                     if " failed on " in ln), "")
        return f"controller raised ({', '.join(f'{k} {v}x' for k, v in raised.items())}): {line.strip()}"
    return None


def _tail(result: dict) -> str:
    lines = [ln for ln in (result.get("stderr_tail") or "").strip().splitlines() if ln.strip()]
    return lines[-1].strip() if lines else "(no output)"


def _av_ids(folder: Path) -> list[str]:
    try:
        return [a["id"] for a in tomllib.loads((folder / "scenario.toml").read_text()).get("av", [])]
    except (OSError, ValueError, KeyError, TypeError):
        return []


def contact_kinds(folder: Path, av_ids: list[str]) -> dict[str, dict[str, int]]:
    """Per AV its contacts by kind (:data:`CONTACT_KINDS`), counted from the run's ``collision`` events."""
    out = {a: dict.fromkeys(CONTACT_KINDS, 0) for a in av_ids}
    try:
        lines = (folder / "events.jsonl").read_text(errors="replace").splitlines()
    except OSError:
        return out
    for ln in lines:
        if '"collision"' not in ln:
            continue
        try:
            e = json.loads(ln)
        except ValueError:
            continue
        if e.get("event") != "collision" or e.get("av") not in out:
            continue
        other = e.get("other")
        kind = "boundary" if other == "boundary" else "av" if other in out else "vehicle"
        out[e["av"]][kind] += 1
    return out


def junction_columns(summary: dict, av: dict) -> dict[str, Any]:
    """The junction columns of one AV's row (empty for a run without junction segments).

    ``junctions``: the AV's passages (:data:`JUNCTION_FIELDS`); ``episode_junctions``: the episode's humans
    per junction segment (:data:`EPISODE_JUNCTION_FIELDS` and ``human_time_by_movement``, a list of
    {``movement``, ``time_s``}: the humans' median time through per movement); and over the AV's passages
    the largest wait, the smallest PET and the largest time through over the run's median human's on the
    same movement.
    """
    if not summary.get("junctions") and not av.get("junctions"):
        return {}
    own = [{k: j.get(k) for k in JUNCTION_FIELDS} for j in av.get("junctions") or []]
    eps = [{**{k: j.get(k) for k in EPISODE_JUNCTION_FIELDS},
            "human_time_by_movement": [{"movement": m, "time_s": t}
                                       for m, t in (j.get("human_time_by_movement_s") or {}).items()]}
           for j in summary.get("junctions") or []]
    ratios = [j["time_through_s"] / j["human_median_time_s"] for j in own
              if j["time_through_s"] and j["human_median_time_s"]]
    pets = [j["min_pet_s"] for j in own if j["min_pet_s"] is not None]
    return {
        "junction_passages": len(own),
        "junction_wait_max_s": max((j["waited_s"] or 0.0 for j in own), default=None),
        "junction_min_pet_s": min(pets, default=None),
        "junction_time_ratio_max": max(ratios, default=None),
        "junctions": own,
        "episode_junctions": eps,
    }


def rows(ep: Episode, folder: Path) -> list[dict[str, Any]]:
    """The table rows of one recorded episode (one per AV; a failed one's metrics are empty)."""
    rec = read_record(folder) or {}
    s = complete_summary(folder) if rec.get("status") == "ok" else None
    cell = ep.cell
    base: dict[str, Any] = {
        "cell": cell.name, "scenario": cell.scenario, "variant": cell.variant, "controller": cell.controller,
        **{k: None for k in ("demand_scale", "demand_vph", "avs")}, **dict(cell.axes),
        "seed": ep.seed, "status": rec.get("status", "missing"), "error": rec.get("error"),
        "attempts": rec.get("attempts"), "episode_collisions": None, "episode_fallback_steps": None,
        "steps": None, "sim_time_s": None, "wall_time_s": rec.get("wall_time_s"),
        "engine_overhead_s": rec.get("engine_overhead_s"), "task_to_run_s": rec.get("task_to_run_s"),
        "node": rec.get("node"), "run_id": rec.get("run_id"),
        "folder": ep.key,
    }
    if s is not None:
        base.update(episode_collisions=s.get("collisions"), episode_fallback_steps=s.get("fallback_steps"),
                    steps=s.get("steps"), sim_time_s=s.get("sim_time_s"))
    out = []
    avs = s["avs"] if s is not None else [{"id": i} for i in _av_ids(folder)]
    kinds = contact_kinds(folder, [a["id"] for a in avs]) if s is not None else {}
    for a in avs:
        r = {**base, "av": a["id"], **{k: None for k in AV_FIELDS}, "decision_p50_ms": None,
             "decision_p99_ms": None, "controller_errors": None}
        if s is not None:
            dm = a.get("decision_ms") or {}
            r.update(decision_p50_ms=dm.get("p50"), decision_p99_ms=dm.get("p99"),
                     controller_errors=controller_errors(folder, a["id"]))
            for k, v in a.items():
                if k not in _SKIP and (v is None or isinstance(v, (bool, int, float, str))):
                    r[k] = v
            r.update({f"contacts_{k}": n for k, n in kinds[a["id"]].items()})
            r.update(junction_columns(s, a))
        out.append(r)
    return out


def write_table(out: Path, rows_: list[dict]) -> Path:
    """Write ``episodes.parquet`` atomically (a temporary file renamed over the old one)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols: dict[str, None] = {}
    for r in rows_:
        cols.update(dict.fromkeys(r))
    table = pa.Table.from_pylist([{k: r.get(k) for k in cols} for r in rows_])
    f = out / TABLE
    tmp = out / f".{TABLE}.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, f)
    return f


def read_table(out: Path) -> list[dict]:
    """The rows of ``episodes.parquet``."""
    import pyarrow.parquet as pq

    return pq.read_table(out / TABLE).to_pylist()
