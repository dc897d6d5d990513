"""cosim study / cosim report: study files, the Ray engine with real cosim runs, resume, failures, clusters."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cosim.cli import main as cli
from cosim.core.errors import UserError
from cosim.study import report, results, spec

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
       "RAY_USAGE_STATS_ENABLED": "0"}


def study_file(tmp: Path, body: str, name: str = "s.toml") -> Path:
    f = tmp / name
    f.write_text(body)
    return f


def cosim(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cosim", *args], capture_output=True, text=True, env=ENV, **kw)


def records(out: Path) -> dict[str, dict]:
    return {f"{f.parent.parent.name}/{f.parent.name}": json.loads(f.read_text()) for f in out.glob("*/s*/study.json")}


GOOD = 'scenarios = ["parking-6x4"]\ncontrollers = ["reference"]\nseeds = { first = 1, count = 2 }\n'


# ------------------------------------------------------------------------------------------ study files


@pytest.mark.parametrize(
    "body, field, value, expected",
    [
        (GOOD + "[grid]\nspeed = [1, 2]\n", "grid.speed", "[1, 2]", "a known axis"),
        (GOOD.replace("{ first = 1, count = 2 }", "[]"), "seeds", "[]", "a non-empty list"),
        (GOOD.replace("count = 2", "count = 0"), "seeds.count", "0", "a positive integer"),
        (GOOD.replace('"parking-6x4"', '"no-such-lot"'), "scenarios[0]", '"no-such-lot"', "a built-in scenario"),
        (GOOD.replace('"reference"', '"nope"'), "controllers[0]", '"nope"', "one of aif"),
        (GOOD.replace('"reference"', '"aif:colour=red"'), "controllers[0]", '"aif:colour=red"',
         "unknown option 'colour'"),
        (GOOD.replace('"reference"', '"aif:vfe=maybe"'), "controllers[0]", '"aif:vfe=maybe"', "expected on or off"),
        (GOOD.replace("count = 2", 'count = "2"'), "seeds.count", '"2"', "a positive integer"),
        (GOOD + "[episode]\ndeadline_ms = nan\n", "episode.deadline_ms", "nan", "a positive number"),
        (GOOD + "[episode]\ntimeout_s = inf\n", "episode.timeout_s", "inf", "a positive number"),
        (GOOD + "[episode]\nretries = -1\n", "episode.retries", "-1", "a non-negative integer"),
        (GOOD + "[grid]\ndemand_scale = [1.0]\n", "grid.demand_scale", "1", "scenarios with human flows"),
        (GOOD + "[grid]\navs = [3]\n", "grid.avs", "3", "at most 2"),
        (GOOD + "colour = 1\n", "colour", "1", "one of the fields"),
        (GOOD + "[grid]\nplant = [{ steer_gain = -0.5 }]\n", "grid.plant[0].steer_gain", "-0.5",
         "a positive number"),
        (GOOD + "[grid]\nplant = [{}, { throttle_gain = nan }]\n", "grid.plant[1].throttle_gain", "nan",
         "a positive number"),
        (GOOD + "[grid]\nplant = [{ wheel = 1 }]\n", "grid.plant[0].wheel", "1", "one of the fields throttle_gain"),
        (GOOD + "[grid]\nplant = [0.6]\n", "grid.plant[0]", "0.6", "a table of plant mismatch fields"),
        (GOOD + "[grid]\nplant = [{ delay_steps = 1.5 }]\n", "grid.plant[0].delay_steps", "1.5", "an integer"),
        (GOOD + "[grid]\nplant = [{ delay_steps = 5000 }]\n", "'plant.delay_steps'", "5000", "shorter than the run"),
        (GOOD + "[grid]\nplant = [{}, {}]\n", "grid.plant", "[{}, {}]", "distinct tables"),
    ],
)
def test_a_bad_study_file_is_one_line_naming_file_field_value_and_expectation(tmp_path, capsys, body, field, value,
                                                                            expected):
    f = study_file(tmp_path, body)
    assert cli(["study", str(f), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert str(f) in err and f"{field} = {value}" in err and expected in err, err
    assert not (tmp_path / "out").exists()


def test_a_bad_study_file_exits_2_without_a_traceback(tmp_path):
    r = cosim("study", str(study_file(tmp_path, "scenarios = 3\n")), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "scenarios = 3: expected a non-empty list" in r.stderr
    assert "Traceback" not in r.stderr
    r = cosim("study", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "missing.toml: cannot read" in r.stderr


def test_the_repository_studies_load_with_the_sizes_of_docs_results():
    p = spec.load(ROOT / "studies" / "parking.toml")
    assert len(p.episodes()) == 2 * 3 * 100
    r = spec.load(ROOT / "studies" / "roads.toml")
    assert len(r.cells()) == 4 * 3 * 2 * 3 and len(r.episodes()) == 72 * 20
    assert r.episode.deadline_ms == 2000
    names = {c.name for c in r.cells()}
    assert "unmarked-two-way-d1200-av3-sumo" in names


def test_a_scenario_variant_keeps_the_files_fields_and_applies_the_axes(tmp_path):
    import tomllib

    st = spec.parse({"scenarios": ["unmarked-road"], "controllers": ["aif"], "seeds": [1],
                     "grid": {"demand_vph": [600], "avs": [3]}}, "s.toml", tmp_path)
    (cell,) = st.cells()
    v = tomllib.loads(spec.derived_scenario(cell))
    orig = tomllib.loads(st.files["unmarked-road"].read_text())
    assert v["name"] == "unmarked-road-d600-av3" and cell.name == "unmarked-road-d600-av3-aif"
    assert {k: v[k] for k in ("network", "seed", "steps", "description")} == {
        k: orig[k] for k in ("network", "seed", "steps", "description")}
    assert math.isclose(sum(f["vehs_per_hour"] for f in v["flow"]), 600, abs_tol=0.01)
    assert [f["route"] for f in v["flow"]] == [f["route"] for f in orig["flow"]]
    assert [a["id"] for a in v["av"]] == ["av0", "av1", "av2"] and {a["goal"] for a in v["av"]} == {"exit"}
    scaled = spec.parse({"scenarios": ["unmarked-road"], "controllers": ["aif"], "seeds": [1],
                         "grid": {"demand_scale": [0.5]}}, "s.toml", tmp_path).cells()[0]
    v = tomllib.loads(spec.derived_scenario(scaled))
    assert [f["vehs_per_hour"] for f in v["flow"]] == [f["vehs_per_hour"] / 2 for f in orig["flow"]]


def test_the_plant_axis_sets_the_scenarios_plant_table_per_cell(tmp_path):
    import tomllib

    st = spec.parse({"scenarios": ["parking-6x4"], "controllers": ["aif", "aif:vfe=off"], "seeds": [1, 2],
                     "grid": {"plant": [{}, {"throttle_gain": 0.7, "steer_gain": 0.6}]}}, "s.toml", tmp_path)
    names = [c.name for c in st.cells()]
    assert names == ["parking-6x4-plant-nominal-aif", "parking-6x4-plant-nominal-aif_vfe-off",
                     "parking-6x4-plant-throttle_gain0.7-steer_gain0.6-aif",
                     "parking-6x4-plant-throttle_gain0.7-steer_gain0.6-aif_vfe-off"]
    assert len(st.episodes()) == 8
    nominal, mismatch = (tomllib.loads(spec.derived_scenario(st.cells()[i])) for i in (0, 2))
    assert "plant" not in nominal
    assert mismatch["plant"] == {"throttle_gain": 0.7, "steer_gain": 0.6}
    orig = tomllib.loads(st.files["parking-6x4"].read_text())
    assert {k: v for k, v in mismatch.items() if k not in ("plant", "name")} == {
        k: v for k, v in orig.items() if k != "name"}
    # a scenario file with its own [plant]: the axis's table replaces it, {} is the nominal plant
    own = study_file(tmp_path, st.files["parking-6x4"].read_text() + "\n[plant]\ndrag = 0.2\n", "lot.toml")
    st = spec.parse({"scenarios": [str(own)], "controllers": ["aif"], "seeds": [1],
                     "grid": {"plant": [{}, {"delay_steps": 2}]}}, "s.toml", tmp_path)
    assert [tomllib.loads(spec.derived_scenario(c)).get("plant") for c in st.cells()] == [None, {"delay_steps": 2}]


def test_studies_mismatch_is_the_grid_of_docs_mismatch():
    st = spec.load(ROOT / "studies" / "mismatch.toml")
    assert st.grid["plant"] == ("nominal", "throttle_gain=0.7,steer_gain=0.6")
    assert {c.scenario for c in st.cells()} == {"parking-6x4", "parking-10x6"}
    assert {"aif", "aif:vfe=off"} <= set(st.controllers)


def test_the_toml_writer_round_trips_tables_and_inline_tables():
    import tomllib

    d = {"name": "x", "process_noise": [0.0, 0.1, 0.0, 0.0, 0.0], "vehicle": {"length": 4.5, "width": 1.8},
         "av": [{"id": "av0", "goal": "B1", "start": {"x": 1.0, "y": -2.5, "h": 0.1, "speed": 0.0}}]}
    assert tomllib.loads(spec.dump_toml(d)) == d


def test_wilson_intervals():
    lo, hi = report.wilson(5, 10)
    assert math.isclose(lo, 0.2366, abs_tol=1e-4) and math.isclose(hi, 0.7634, abs_tol=1e-4)
    lo, hi = report.wilson(0, 10)
    assert lo == 0.0 and math.isclose(hi, 0.2775, abs_tol=1e-4)
    assert report.wilson(0, 0) == (0.0, 1.0)
    lo, hi = report.wilson(100, 100)
    assert hi == 1.0 and 0.96 < lo < 0.97
    # every interval holds its share, exactly at the ends (n = 10 rounds the plain formula's top to 1 - 1e-16)
    for n in range(1, 200):
        for k in range(n + 1):
            lo, hi = report.wilson(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0, (k, n)
        assert report.wilson(n, n)[1] == 1.0 and report.wilson(0, n)[0] == 0.0


# ------------------------------------------------------------------------------------------ real studies


SMALL = """name = "small"
scenarios = ["parking-6x4", "unmarked-road"]
controllers = ["reference", "sumo"]
seeds = { first = 1, count = 2 }
[episode]
steps = 30
timeout_s = 300
retries = 0
"""


@pytest.mark.slow
def test_a_small_study_on_two_workers_records_every_episode_and_reports(tmp_path):
    out = tmp_path / "out"
    r = cosim("study", str(study_file(tmp_path, SMALL)), "--out", str(out), "--workers", "2", timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    recs = records(out)
    assert sorted(recs) == sorted(f"{s}-{c}/s{k}" for s in ("parking-6x4", "unmarked-road")
                                  for c in ("reference", "sumo") for k in (1, 2))
    assert all(x["status"] == "ok" and x["attempts"] == 1 for x in recs.values())
    assert len({x["run_id"] for x in recs.values()}) == 8  # episodes never share bus keys
    for key, x in recs.items():
        s = json.loads((out / key / "summary.json").read_text())
        assert s["steps"] == 30 and s["run_id"] == x["run_id"] and s["seed"] == x["seed"]
        assert s["controller"] == key.split("/")[0].rsplit("-", 1)[1]
        assert (out / key / "trajectories.csv").stat().st_size > 0 and (out / key / "scenario.toml").is_file()
        assert 0 <= x["engine_overhead_s"] < 30  # measured; the target (<= 1 s) is in docs/performance.md
    rows = results.read_table(out)
    assert len(rows) == 4 * 2 + 4 * 1  # 2 AVs in the lot, 1 on the road
    assert {(x["cell"], x["seed"], x["av"]) for x in rows} == {
        (f"parking-6x4-{c}", k, a) for c in ("reference", "sumo") for k in (1, 2) for a in ("av0", "av1")} | {
        (f"unmarked-road-{c}", k, "av0") for c in ("reference", "sumo") for k in (1, 2)}
    ref = [x for x in rows if x["controller"] == "reference"]
    assert all(x["decision_p50_ms"] is not None and x["controller_errors"] == 0 for x in ref)
    rd = cosim("report", str(out))
    assert rd.returncode == 0, rd.stderr
    assert "| parking-6x4-reference | 2 | 0 |" in rd.stdout and "| unmarked-road-sumo |" in rd.stdout
    assert (out / "report.md").read_text() in rd.stdout
    for p in ("success_collisions.png", "latency.png", "time_to_goal.png"):
        assert (out / p).stat().st_size > 1000
    again = cosim("study", str(out / "study.toml"), "--out", str(out), "--workers", "2", timeout=120)
    assert again.returncode == 0 and "8 finished earlier, 0 to run" in again.stderr
    assert records(out) == recs


@pytest.mark.slow
def test_an_episode_whose_controller_crashes_is_recorded_failed_and_the_study_goes_on(tmp_path):
    body = ('name = "faulty"\nscenarios = ["parking-6x4"]\ncontrollers = ["crash", "reference"]\nseeds = [1]\n'
            "[episode]\nsteps = 25\ntimeout_s = 300\nretries = 1\n")
    out = tmp_path / "out"
    r = cosim("study", str(study_file(tmp_path, body)), "--out", str(out), "--workers", "2", "--no-progress",
              timeout=900)
    assert r.returncode == 1, r.stderr[-3000:]
    recs = records(out)
    bad, good = recs["parking-6x4-crash/s1"], recs["parking-6x4-reference/s1"]
    assert bad["status"] == "failed" and bad["attempts"] == 2
    assert "controller raised" in bad["error"] and "injected failure at step" in bad["error"]
    assert good["status"] == "ok"
    assert "parking-6x4-crash/s1 failed after 2 attempt(s)" in r.stderr
    rows = results.read_table(out)
    assert [(x["status"], x["av"]) for x in rows if x["controller"] == "crash"] == [("failed", "av0"),
                                                                                     ("failed", "av1")]
    assert all(x["reached"] is None for x in rows if x["status"] == "failed")
    assert "| parking-6x4-crash | 0 | 1 |" in cosim("report", str(out)).stdout


@pytest.mark.slow
def test_ctrl_c_stops_cleanly_and_the_next_call_resumes(tmp_path):
    # episodes long enough (1500 steps, seconds each) that the second one is running when the signal comes
    body = ('name = "resume"\nscenarios = ["parking-6x4"]\ncontrollers = ["reference"]\n'
            "seeds = { first = 1, count = 3 }\n[episode]\nsteps = 1500\ntimeout_s = 300\nretries = 0\n")
    f, out = study_file(tmp_path, body), tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-m", "cosim", "study", str(f), "--out", str(out), "--workers", "1",
                          "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        deadline = time.monotonic() + 300
        while not records(out) and time.monotonic() < deadline and p.poll() is None:
            time.sleep(0.5)
        first = records(out)
        assert len(first) == 1, p.stderr.read() if p.poll() is not None else "no episode finished"
        time.sleep(1)  # the second episode is running
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 130, err[-3000:]
    assert "run the same command to resume" in err and "Traceback" not in err
    kept = records(out)
    assert all(x["status"] == "ok" for x in kept.values()) and len(kept) < 3
    assert {k: v["run_id"] for k, v in kept.items() if k in first} == {k: v["run_id"] for k, v in first.items()}
    assert not list(out.glob("*/.s*"))  # no half-written folder
    assert len(results.read_table(out)) == 2 * len(kept)
    r = cosim("study", str(f), "--out", str(out), "--workers", "1", "--no-progress", timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"{len(kept)} finished earlier, {3 - len(kept)} to run" in r.stderr
    done = records(out)
    assert len(done) == 3 and all(x["status"] == "ok" for x in done.values())
    assert {k: done[k]["run_id"] for k in kept} == {k: v["run_id"] for k, v in kept.items()}  # not run again


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ray_node(args: list[str], log: Path) -> subprocess.Popen:
    ray = str(Path(sys.executable).with_name("ray"))
    return subprocess.Popen([ray, "start", "--block", "--node-ip-address", "127.0.0.1", "--num-cpus", "1",
                             "--disable-usage-stats", *args], stdout=log.open("w"), stderr=subprocess.STDOUT,
                            env=ENV)


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.terminate()  # ray start --block stops the processes it started
        try:
            p.wait(timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.mark.slow
def test_a_two_node_loopback_cluster_loses_a_node_and_the_study_completes(tmp_path):
    port = _free_port()
    head = _ray_node(["--head", "--port", str(port), "--include-dashboard", "false", "--node-name", "head"],
                     tmp_path / "head.log")
    node2 = study = None
    try:
        time.sleep(8)
        node2 = _ray_node(["--address", f"127.0.0.1:{port}", "--node-name", "node2"], tmp_path / "node2.log")
        body = ('name = "cluster"\nscenarios = ["parking-6x4"]\ncontrollers = ["reference"]\n'
                "seeds = { first = 1, count = 5 }\n[episode]\nsteps = 40\ntimeout_s = 300\nretries = 0\n")
        out = tmp_path / "out"
        time.sleep(5)
        study = subprocess.Popen([sys.executable, "-m", "cosim", "study", str(study_file(tmp_path, body)), "--out",
                                  str(out), "--address", f"127.0.0.1:{port}", "--no-progress"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
        deadline = time.monotonic() + 400
        while time.monotonic() < deadline and study.poll() is None:
            if any(x["node"] == "node2" for x in records(out).values()):
                break
            time.sleep(0.5)
        on2 = {k: v["run_id"] for k, v in records(out).items() if v["node"] == "node2"}
        assert on2, "no episode ran on the second node"
        time.sleep(2)  # node2 is running its next episode
        _stop(node2)
        _, err = study.communicate(timeout=900)
        assert study.returncode == 0, err[-3000:]
    finally:
        if study is not None and study.poll() is None:
            study.kill()
            study.communicate()
        for p in (node2, head):
            if p is not None:
                _stop(p)
    recs = records(out)
    assert len(recs) == 5 and all(x["status"] == "ok" for x in recs.values())
    assert {k: recs[k]["run_id"] for k in on2} == on2  # finished episodes of the lost node are kept
    assert {x["node"] for x in recs.values()} == {"head", "node2"}
    assert len(results.read_table(out)) == 10


def test_complete_seeds_keeps_the_seeds_every_cell_has_finished():
    def row(cell, seed, status="ok", av="av0"):
        return {"cell": cell, "seed": seed, "status": status, "av": av}

    rows = [row("a", 1), row("a", 1, av="av1"), row("b", 1, "failed"),  # seed 1: both cells ended
            row("a", 2), row("b", 2, "missing"),                         # seed 2: b not run yet
            row("a", 3), row("b", 3), row("a", 5), row("b", 5), row("a", 4)]
    kept, seeds = report.complete_seeds(rows)
    assert seeds == [1, 3, 5]
    assert kept == [r for r in rows if r["seed"] in (1, 3, 5)]
    assert report._seed_ranges([1, 2, 3, 5, 7, 8]) == "1–3, 5, 7–8"
    assert report.complete_seeds([row("a", 1, "missing")]) == ([], [])


def test_the_road_table_sums_contacts_by_kind_and_takes_the_cells_extremes():
    def row(seed, av, speed, human, ttc, lat, **contacts):
        return {"cell": "road-aif", "scenario": "road", "controller": "aif", "seed": seed, "av": av,
                "status": "ok", "reached": True, "time_to_goal_s": 10.0, "decision_p50_ms": 1.0,
                "decision_p99_ms": 2.0, "episode_collisions": sum(contacts.values()), "episode_fallback_steps": 0,
                "segments_total": 4, "segments_completed": 4, "av_speed_mps": speed, "human_speed_mps": human,
                "min_ttc_s": ttc, "min_lateral_clearance_m": lat, "human_hard_brakes": 0,
                **{f"contacts_{k}": contacts.get(k, 0) for k in results.CONTACT_KINDS}}

    rows = [row(1, "av0", 12.0, 10.0, 3.0, 1.0, vehicle=2), row(1, "av1", 14.0, None, None, 0.5, boundary=1),
            row(2, "av0", 13.0, 12.0, 1.0, 2.0)]
    [c] = report.cells(rows)
    r = c["road"]
    assert r["contacts"] == {"vehicle": 2, "av": 0, "boundary": 1} and r["contact_episodes"] == 1
    assert (r["min_ttc_s"], r["median_min_ttc_s"]) == (1.0, 2.0)
    assert (r["min_lateral_clearance_m"], r["median_min_lateral_clearance_m"]) == (0.5, 1.0)
    assert r["av_speed_mps"] == 13.0 and r["human_speed_mps"] == 11.0
    assert math.isclose(r["speed_ratio"], 25.0 / 22.0)  # only the AV runs with a human on their stretch
    assert "| road-aif | 3 (1) vehicle 2, boundary 1 | 100 % | 13.0 / 11.0 | 1.14 | 0.00 | 1.00 (2.00) " \
           "| 0.50 (1.00) |" in report.markdown([c])


def test_a_report_of_a_folder_without_a_study_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="not a study folder"):
        report.main(tmp_path)


@pytest.mark.slow
def test_an_attempt_past_its_timeout_is_stopped_and_counts_as_failed(tmp_path):
    from cosim.study import episode

    st = spec.parse({"scenarios": ["parking-6x4"], "controllers": ["reference"], "seeds": [1]}, "s.toml", tmp_path)
    t = episode.EpisodeTask("parking-6x4-reference/s1", spec.derived_scenario(st.cells()[0]), "reference", 1,
                            f"timeout-{os.getpid()}", 250.0, 12.0, 100_000, "brake", time.time())
    t0 = time.monotonic()
    res = episode.run(t)
    assert res["timed_out"] and time.monotonic() - t0 < 12.0 + episode.STOP_GRACE_S + 5
    folder = tmp_path / "ep"
    folder.mkdir()
    for name, data in res["files"].items():
        (folder / name).write_bytes(data)
    assert results.failure(folder, res).startswith("timed out")
    assert results.complete_summary(folder) is None  # an interrupted run is no episode
    ps = subprocess.run(["pgrep", "-f", t.run_id], capture_output=True, text=True)
    assert ps.stdout.strip() == ""  # the run and its controllers are gone


def _environ(pid: int) -> dict[str, str]:
    try:
        raw = Path(f"/proc/{pid}/environ").read_bytes()
    except OSError:
        return {}
    return dict(kv.split("=", 1) for kv in raw.decode(errors="replace").split("\0") if "=" in kv)


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="reads /proc")
def test_an_episodes_simulator_and_controllers_run_with_one_thread_per_numeric_library(tmp_path):
    import threading

    from cosim.study import engine, episode

    st = spec.parse({"scenarios": ["parking-6x4"], "controllers": ["reference"], "seeds": [1]}, "s.toml", tmp_path)
    t = episode.EpisodeTask("parking-6x4-reference/s1", spec.derived_scenario(st.cells()[0]), "reference", 1,
                            f"threads-{os.getpid()}", 250.0, 300.0, 200, "brake", time.time())
    for k in engine.EPISODE_ENV:  # restored after the test: the task sets them in this process
        os.environ.pop(k, None)
    seen: dict[int, dict[str, str]] = {}
    out: dict = {}
    th = threading.Thread(target=lambda: out.update(engine.episode(t)))
    th.start()
    try:
        while th.is_alive():
            ps = subprocess.run(["pgrep", "-f", t.run_id], capture_output=True, text=True).stdout.split()
            for pid in map(int, ps):  # cosim run --run-id ID and cosim controller --run ID
                if pid not in seen and (env := _environ(pid)):
                    seen[pid] = env
            time.sleep(0.05)
    finally:
        th.join()
        for k in engine.EPISODE_ENV:
            os.environ.pop(k, None)
    assert out["returncode"] == 0, out.get("stderr_tail")
    assert len(seen) >= 3, seen.keys()  # the simulator and the two AVs' controller processes
    for env in seen.values():
        assert {k: env.get(k) for k in engine.EPISODE_ENV} == engine.EPISODE_ENV


@pytest.mark.slow
def test_episodes_reuse_ray_workers_and_each_gets_a_fresh_cosim_run(tmp_path):
    body = ('name = "reuse"\nscenarios = ["parking-6x4"]\ncontrollers = ["reference"]\n'
            "seeds = { first = 1, count = 3 }\n[episode]\nsteps = 10\ntimeout_s = 300\nretries = 0\n")
    out = tmp_path / "out"
    r = cosim("study", str(study_file(tmp_path, body)), "--out", str(out), "--workers", "1", "--no-progress",
              timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    recs = records(out)
    assert len(recs) == 3 and all(x["status"] == "ok" for x in recs.values())
    assert len({x["worker_pid"] for x in recs.values()}) < 3  # a worker runs more than one episode
    assert len({x["run_id"] for x in recs.values()}) == 3
    for key, x in recs.items():
        s = json.loads((out / key / "summary.json").read_text())
        assert s["run_id"] == x["run_id"] and s["steps"] == 10  # its own cosim run, start to end
