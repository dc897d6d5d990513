"""The road study's report: earlier reports' records beside new run folders, and only complete seeds."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location("bench_roads", Path(__file__).parents[1] / "bench" / "roads.py")
roads = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(roads)


def rec(road="unmarked-road", dem=200, n=1, c="aif", seed=1, **kw):
    r = {"run": f"{road}-d{dem}-av{n}-{c}-s{seed}", "road": road, "demand_vph": dem, "avs": n, "controller": c,
         "seed": seed, "steps": 400, "humans": 5, "collisions": 0, "collisions_by_kind": {},
         "segments_completed": 4, "segments_total": 4, "av_speed_mps": 12.0, "human_speed_mps": 11.0,
         "human_hard_brakes": 0, "min_ttc_s": 3.0, "min_lateral_clearance_m": 0.8, "truncated": False,
         "all_segments": True, "demand_backlog_flows": [], "fallback_steps": 0, "wall_time_s": 20.0}
    r.update(kw)
    return r


def test_a_run_made_again_is_taken_from_its_folder_and_compared():
    new = [rec(seed=2), rec(seed=1, wall_time_s=31.0)]  # seed 1 made again: only its wall time differs
    old = [rec(seed=1), rec(seed=3)]
    merged, src = roads.merge(new, old)
    assert sorted(r["seed"] for r in merged) == [1, 2, 3]
    assert next(r for r in merged if r["seed"] == 1)["wall_time_s"] == 31.0
    assert src["from_run_folders"] == 2 and src["from_earlier_reports"] == 1
    assert src["made_again_identical"] == 1 and src["made_again_differing"] == []
    _, src = roads.merge([rec(seed=1, human_hard_brakes=2)], old)
    assert src["made_again_identical"] == 0
    assert src["made_again_differing"] == ["unmarked-road-d200-av1-aif-s1 (human_hard_brakes)"]
    merged, _ = roads.merge([], old + [rec(seed=3, collisions=1)])  # the same run in two reports: once
    assert [r["collisions"] for r in merged if r["seed"] == 3] == [0]


def test_only_seeds_complete_in_every_cell_are_reported():
    recs = [rec(c=c, seed=s) for c in ("aif", "sumo") for s in (1, 2)] + [rec(c="aif", seed=3)]
    kept, seeds, left = roads.complete_seeds(recs)
    assert seeds == [1, 2] and left == [3]
    assert len(kept) == 4 and all(r["seed"] != 3 for r in kept)
    rows = roads.cells(kept)
    assert {r["runs"] for r in rows} == {2}


def test_a_file_that_is_no_report_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "roads.json"
    bad.write_text(json.dumps({"cells": []}))
    with pytest.raises(ValueError, match=r"roads\.json.*expected the roads\.json of an earlier"):
        roads.load_earlier(bad)
    assert roads.main(["--report", str(tmp_path / "runs"), "--with", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "error: --with" in err and str(bad) in err and "Traceback" not in err
    assert roads.main(["--report", str(tmp_path / "runs"), "--with", str(tmp_path / "missing.json")]) == 2


def test_the_committed_road_records_load():
    runs = roads.load_earlier(Path(__file__).parents[1] / "docs" / "roads-runs.json")
    kept, seeds, left = roads.complete_seeds(runs)
    assert len(kept) == len(runs) and left == []  # the docs report over complete seeds only
    assert len(runs) == len(seeds) * len(roads.ROADS) * len(roads.DEMANDS) * len(roads.AV_COUNTS) * 3
