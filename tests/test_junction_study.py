"""The junction study (studies/junctions.toml): its cells, the report's junction table and its pairing with
the sumo baseline, a real small study, and the plot's segments of per-AV routes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from cosim.core.errors import UserError
from cosim.study import report, results, spec

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
       "RAY_USAGE_STATS_ENABLED": "0"}
SCENES = ("crossroads-left", "crossroads-straight", "crossroads-right", "t-junction-left", "t-junction-right",
          "roundabout", "merge")


def test_the_junction_study_has_every_cell_of_the_targets():
    st = spec.load(ROOT / "studies" / "junctions.toml")
    names = {c.name for c in st.cells()}
    want = {f"unmarked-{s}-av{n}-{c}" for s in SCENES for n in (1, 3) for c in ("aif", "sumo")}
    want |= {f"unmarked-town-av3-{c}" for c in ("aif", "sumo")}
    assert names == want
    assert st.seeds == tuple(range(1, 21)) and len(st.episodes()) == len(want) * 20 == 600
    assert st.episode.all_steps
    three = spec.derived_scenario(next(c for c in st.cells() if c.name == "unmarked-crossroads-left-av3-aif"))
    assert spec.tomllib.loads(three)["network"]["turn"] == "left"
    assert [a.get("from") for a in spec.tomllib.loads(three)["av"]] == [None, "NC", "WC"]


def test_a_scenario_entry_with_its_own_grid_replaces_the_studys_axes(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('scenarios = ["unmarked-road", { scenario = "unmarked-two-way", grid = { avs = [2] } }]\n'
                 'controllers = ["sumo"]\nseeds = [1]\n[grid]\navs = [1, 3]\ndemand_scale = [1.0]\n')
    st = spec.load(f)
    assert [c.name for c in st.cells()] == ["unmarked-road-x1-av1-sumo", "unmarked-road-x1-av3-sumo",
                                            "unmarked-two-way-x1-av2-sumo"]
    f.write_text('scenarios = [{ scenario = "unmarked-road", grid = { avs = [0] } }]\n'
                 'controllers = ["sumo"]\nseeds = [1]\n')
    with pytest.raises(UserError, match=r"s\.toml: scenarios\[0\]\.grid\.avs\[0\] = 0: expected a positive integer"):
        spec.load(f)
    f.write_text('scenarios = [{ scenario = "unmarked-road", axes = 1 }]\ncontrollers = ["sumo"]\nseeds = [1]\n')
    with pytest.raises(UserError, match=r"scenarios\[0\]\.axes = 1: expected only the fields scenario, grid"):
        spec.load(f)
    f.write_text('scenarios = ["unmarked-road"]\ncontrollers = ["sumo"]\nseeds = [1]\n[episode]\nall_steps = 1\n')
    with pytest.raises(UserError, match=r"s\.toml: episode\.all_steps = 1: expected true or false"):
        spec.load(f)


def _row(controller: str, seed: int, av: str, hum_mean: float, by_move: dict, passages: list[dict], **kw) -> dict:
    return {"cell": f"x-av1-{controller}", "variant": "x-av1", "controller": controller, "seed": seed,
            "status": "ok", "av": av, "reached": True, "decision_p50_ms": 3.0,
            "contacts_vehicle": 0, "contacts_av": 0, "contacts_boundary": 0,
            "junction_min_pet_s": min((p["min_pet_s"] for p in passages), default=None),
            "junction_wait_max_s": max((p["waited_s"] for p in passages), default=None),
            "junctions": passages, **kw,
            "episode_junctions": [{
                "segment": 2, "junction": "C", "from": "SC", "to": "CW", "human_time_mean_s": hum_mean,
                "human_time_by_movement": [{"movement": m, "time_s": t} for m, t in by_move.items()]}]}


def _passage(t: float, segment: int = 2, pet: float = 1.0, wait: float = 0.0) -> dict:
    return {"segment": segment, "junction": "C", "from": "SC", "to": "CW", "movement": "N-left",
            "time_through_s": t, "min_pet_s": pet, "waited_s": wait}


def test_the_report_pairs_each_episode_with_the_same_seeds_sumo_episode():
    rows = [
        _row("aif", 1, "av0", 2.2, {"N-left": 3.0}, [_passage(3.0, pet=0.4, wait=1.5)]),
        _row("aif", 2, "av0", 3.0, {"N-left": 1.0}, [_passage(6.0, segment=5)], contacts_boundary=1),
        _row("sumo", 2, "av0", 2.0, {"N-left": 2.0}, [_passage(2.0)]),  # seed order differs from aif's
        _row("sumo", 1, "av0", 2.0, {"N-left": 4.0}, [_passage(4.0)]),
        {**_row("sumo", 3, "av0", 9.0, {}, []), "status": "failed"},
        _row("aif", 3, "av0", 5.0, {}, []),  # its sumo episode failed: no pair
    ]
    assert report.delay_pairs(rows) == {"x-av1-aif": [1.1, 1.5]}
    # the humans' median per movement pools the ok episodes of both controllers: median(3, 1, 2, 4)
    assert report.human_medians(rows) == {("x-av1", ("C", "SC", "CW"), "N-left"): 2.5}
    js = {c["cell"]: c for c in report.junction_cells(rows)}
    a, s = js["x-av1-aif"], js["x-av1-sumo"]
    assert (a["episodes"], a["reached"], a["av_episodes"]) == (3, 3, 3)
    assert a["contacts"] == {"vehicle": 0, "av": 0, "boundary": 1}
    # segment indices differ between routes; the junction and its edges match the passages
    assert a["time_ratio_median"] == pytest.approx(1.8) and a["time_ratio_max"] == pytest.approx(2.4)
    assert (a["time_ratio_within"], a["passages"]) == (1, 2)
    assert a["delay_ratio_median"] == pytest.approx(1.3) and a["delay_pairs"] == 2
    assert (a["min_pet_s"], a["wait_max_s"]) == (0.4, 1.5)
    assert s["baseline"] and s["episodes"] == 2 and s["delay_pairs"] == 0
    text = report.junction_markdown(list(js.values()))
    assert ("| x-av1-aif | 3 | 3/3 (100 %) | 0 / 0 / 1 | 1.5 | 0.4 (0.7) | 1.80 (2.40), 1/2 | 1.30 (1.50) [2] "
            "| 3.0 |") in text
    assert "| x-av1-sumo | 2 | 2/2 (100 %) |" in text and "| baseline |" in text


def test_rows_without_junctions_get_no_junction_table():
    assert report.junction_cells([{"cell": "p-aif", "status": "ok", "seed": 1, "variant": "p", "controller": "aif",
                                   "episode_junctions": None}]) == []
    assert report.junction_markdown([]) == ""


@pytest.mark.slow
def test_a_small_junction_study_reports_the_junction_columns(tmp_path):
    f = tmp_path / "j.toml"
    f.write_text(f'scenarios = ["{ROOT}/studies/junctions/unmarked-crossroads-left.toml"]\n'
                 'controllers = ["aif", "sumo"]\nseeds = [1]\n[grid]\navs = [1]\n'
                 '[episode]\nsteps = 200\nall_steps = true\ndeadline_ms = 2000\n')
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "cosim", "study", str(f), "--out", str(out), "--workers", "2",
                        "--no-progress"], capture_output=True, text=True, env=ENV, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = {x["controller"]: x for x in results.read_table(out)}
    for x in rows.values():
        assert x["steps"] == 200  # all_steps: the whole time limit, the AV gone after its exit
        assert x["junction_passages"] == 1 and x["junctions"][0]["junction"] == "C"
        assert x["episode_junctions"][0]["humans_through"] > 0
        assert {"contacts_vehicle", "contacts_av", "contacts_boundary"} <= set(x)
    assert rows["aif"]["reached"] and rows["aif"]["junctions"][0]["time_through_s"] > 0
    rd = subprocess.run([sys.executable, "-m", "cosim", "report", str(out)], capture_output=True, text=True, env=ENV)
    assert rd.returncode == 0, rd.stderr
    assert "humans' junction time / sumo's" in rd.stdout
    line = next(ln for ln in rd.stdout.splitlines() if ln.startswith("| unmarked-crossroads-left-av1-aif | 1 | 1/1"))
    assert line.split("|")[8].strip().endswith("[1]")  # paired with the sumo episode of seed 1
    assert "| unmarked-crossroads-left-av1-sumo | 1 |" in rd.stdout


def test_the_plot_draws_each_avs_own_route_segments():
    import networks
    from cosim.viz.plot import network_geometry

    avs = [{"id": "av0", "route": [], "ends": None}, {"id": "av1", "route": [], "ends": ["NC", "CS"]}]
    spec_ = {"kind": "crossroads", "turn": "left"}
    _, _, default, _ = network_geometry(spec_, "x.toml", avs[:1])
    _, _, both, _ = network_geometry(spec_, "x.toml", avs)
    net = networks.resolve(spec_, "x.toml")
    assert [s.polygon.wkb for s in default] == [s.polygon.wkb for s in net.segments]
    own = {s.polygon.wkb for s in both} - {s.polygon.wkb for s in net.segments}
    assert own  # av1's route (north to south) has segments the default route (south, turning left) lacks
    assert any(s.extra.get("from") == "NC" for s in both if s.kind == "junction")
    _, _, by_route, _ = network_geometry(spec_, "x.toml", [avs[0], {"id": "av1", "route": ["NC", "CS"]}])
    assert [s.polygon.wkb for s in by_route] == [s.polygon.wkb for s in both]
