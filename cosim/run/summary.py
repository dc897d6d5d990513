"""``summary.json``: the run's outcome per AV and in total, from the accumulators the step left behind."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cosim.run.goals import Goals
from cosim.run.junction import JunctionMetrics
from cosim.run.metrics import Collisions, Timings
from cosim.run.vehicles import AV


def mean(values: list[float]) -> float | None:
    """Mean rounded to 4 decimals, None for no values."""
    return round(float(np.mean(values)), 4) if len(values) else None


def finite_or_none(v: float) -> float | None:
    """``v`` rounded to 4 decimals, None for infinity (nothing measured)."""
    return None if math.isinf(v) else round(v, 4)


def pct(values: list[float], q: float) -> float | None:
    """The ``q``-th percentile rounded to 4 decimals, None for no values."""
    return round(float(np.percentile(values, q)), 4) if values else None


def _p(values: list[float]) -> dict:
    return {"p50": pct(values, 50), "p99": pct(values, 99)}


def av_summary(av: AV, goals: Goals, junctions: JunctionMetrics | None = None,
               dt: float = 0.1) -> dict:
    """One AV's entry of ``avs``."""
    pos, dh = goals.errors(av)
    t = av.tally
    return {
        "id": av.id,
        "goal": av.goal_name,
        "reached": av.reached,
        "time_to_goal_s": av.time_to_goal,
        "collisions": t.collisions,
        "min_clearance_m": finite_or_none(t.min_clearance),
        "fallback_steps": t.fallback_steps,
        "controller_pid": av.link.pid,
        "position_error_m": round(pos, 4),
        "heading_error_deg": round(math.degrees(dh), 3),
        "decision_ms": _p(t.decision_ms),
        "segments_completed": goals.segments_done(av),
        "segments_total": goals.segments_total(av),
        "av_speed_mps": mean(t.speeds),
        "human_speed_mps": mean(t.human_speeds),
        "min_ttc_s": finite_or_none(t.min_ttc),
        "min_lateral_clearance_m": finite_or_none(t.min_lateral),
        "human_hard_brakes": len(t.hard_brakers),
        "junctions": junctions.av_entries(av.id, dt) if junctions else [],
    }


def summary(*, scenario: str, controller: str, seed: int, run_id: str, dt: float, recorded: int, wall: float,
            status: str, error: str | None, avs: list[AV], goals: Goals, humans: int,
            collisions: Collisions, source: Any, timings: Timings, junctions: JunctionMetrics | None = None) -> dict:
    """The summary.json contract (docs/architecture.md lists its fields)."""
    per_av = [av_summary(av, goals, junctions, dt) for av in avs]
    out = {
        "scenario": scenario,
        "controller": controller,
        "seed": seed,
        "steps": recorded,  # an interrupt between SUMO's step and its recording leaves that step out
        "sim_time_s": round(recorded * dt, 6),
        "wall_time_s": round(wall, 3),
        "status": status,
        "interrupted": status == "interrupted",
        "humans": humans,
        "collisions": sum(a.tally.collisions for a in avs),
        "sumo_collisions": collisions.sumo_collisions,
        "fallback_steps": sum(a.tally.fallback_steps for a in avs),
        "dropped_commands": source.dropped,
        "rejected_messages": dict(sorted(source.rejected.items())),
        "step_ms": _p(timings.step_ms),
        "bus_rtt_ms": _p(source.rtt_ms),
        "sumo_step_ms": _p(timings.sumo_ms),
        "overhead_ms": _p(timings.overhead_ms),
        "segments_completed": sum(a["segments_completed"] for a in per_av),
        "segments_total": sum(a["segments_total"] for a in per_av),
        "av_speed_mps": mean([v for a in avs for v in a.tally.speeds]),
        "human_speed_mps": mean([v for a in avs for v in a.tally.human_speeds]),
        "min_ttc_s": finite_or_none(min((a.tally.min_ttc for a in avs), default=math.inf)),
        "min_lateral_clearance_m": finite_or_none(min((a.tally.min_lateral for a in avs), default=math.inf)),
        "human_hard_brakes": sum(a["human_hard_brakes"] for a in per_av),
        "junctions": junctions.totals(dt) if junctions else [],
        "avs": per_av,
        "run_id": run_id,
    }
    if error:
        out["error"] = error
    return out
