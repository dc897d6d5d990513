"""The road metrics of summary.json (issue 5) in real `cosim run`s whose answers are known in advance."""

import json
import subprocess
import sys

import pytest

import networks

AV_LENGTH = 4.5


def run(tmp_path, scenario_text, *extra, name="s"):
    scen = tmp_path / f"{name}.toml"
    scen.write_text(scenario_text)
    out = tmp_path / f"run-{name}"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "cosim",
            "run",
            str(scen),
            "--controller",
            "reference",
            "--out",
            str(out),
            "--deadline-ms",
            "3000",
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines() if line.strip()]
    return json.loads((out / "summary.json").read_text()), events


def header(network, steps):
    return f'name = "t"\nnetwork = "{network}"\nseed = 1\nstep_length = 0.1\nsteps = {steps}\n'


def av_and_flow(network, steps, route):
    """One AV to the exit and 1800 cars/h on ``route``."""
    return (header(network, steps) + '[[av]]\nid = "av0"\ngoal = "exit"\n'
            f'[[flow]]\ntype = "car"\nroute = "{route}"\nvehs_per_hour = 1800\n')


@pytest.mark.slow
def test_av_alone_completes_every_segment_and_has_no_traffic_metrics(tmp_path):
    s, events = run(tmp_path, header("unmarked-road", 1200) + '[[av]]\nid = "av0"\ngoal = "exit"\n')
    assert s["segments_total"] == len(networks.get("unmarked-road").segments) == 10
    assert s["segments_completed"] == s["segments_total"]
    assert [e["segment"] for e in events if e["event"] == "segment_completed"] == list(range(10))
    assert s["avs"][0]["reached"] and s["collisions"] == 0
    # past the last exit the AV leaves the network (it is no stopped car at the road's end)
    kinds = [e["event"] for e in events]
    assert kinds.index("av_left_network") == kinds.index("goal_reached") + 1
    rows = (tmp_path / "run-s" / "trajectories.csv").read_text().splitlines()
    last_av_step = max(int(r.split(",")[0]) for r in rows[1:] if r.split(",")[2] == "av0")
    assert last_av_step == round(s["avs"][0]["time_to_goal_s"] / 0.1) == s["steps"]  # its last step is recorded
    assert s["humans"] == 0
    assert s["human_speed_mps"] is None and s["min_ttc_s"] is None
    assert s["min_lateral_clearance_m"] is None
    assert s["human_hard_brakes"] == 0
    assert s["av_speed_mps"] > 1.0
    # top level = the one AV
    for k in (
        "segments_completed",
        "segments_total",
        "av_speed_mps",
        "human_speed_mps",
        "min_ttc_s",
        "human_hard_brakes",
    ):
        assert s["avs"][0][k] == s[k]


@pytest.mark.slow
def test_avs_leave_the_road_one_by_one_and_the_run_goes_on(tmp_path):
    avs = "".join(f'[[av]]\nid = "av{i}"\ngoal = "exit"\n' for i in range(2))
    s, events = run(tmp_path, header("unmarked-road", 1400) + avs)
    assert "error" not in s and all(a["reached"] for a in s["avs"]), s
    left = [e for e in events if e["event"] == "av_left_network"]
    assert sorted(e["av"] for e in left) == ["av0", "av1"] and left[0]["step"] < left[1]["step"]
    assert s["collisions"] == 0 and not any(e["event"] == "fatal" for e in events)


@pytest.mark.slow
def test_parked_car_ahead_in_the_corridor_gives_a_small_ttc(tmp_path):
    """AV at 10 m/s, 20 m behind the centre of a parked car in its corridor: TTC at step 0 = 15.5 m / 10 m/s."""
    p = networks.get("unmarked-bottleneck").roadside_spot("P0").spot
    x0 = p.x - 20.0
    text = (
        header("unmarked-bottleneck", 8) + '[[parked]]\nspot = "P0"\n'
        f'[[av]]\nid = "av0"\ngoal = "exit"\nstart = {{ x = {x0}, y = {p.y}, h = 0.0, speed = 10.0 }}\n'
    )
    s, _ = run(tmp_path, text)
    gap = 20.0 - (AV_LENGTH + 4.5) / 2
    assert s["min_ttc_s"] is not None
    assert 0.5 < s["min_ttc_s"] <= gap / 10.0 + 0.05
    assert s["human_speed_mps"] is None  # a parked car is not a human on the stretch
    assert s["human_hard_brakes"] == 0 and s["collisions"] == 0
    assert s["segments_completed"] == 1  # s0 (0-100 m) crossed, no more in 0.8 s


@pytest.mark.slow
def test_flow_in_the_avs_direction_gives_a_human_speed(tmp_path):
    s, _ = run(tmp_path, av_and_flow("unmarked-road", 300, "east"))
    assert s["humans"] > 0
    assert s["human_speed_mps"] is not None and s["human_speed_mps"] > 1.0
    assert s["av_speed_mps"] > 1.0


@pytest.mark.slow
def test_oncoming_flow_on_a_shared_carriageway_gives_lateral_clearance_but_no_human_speed(tmp_path):
    """Oncoming humans pass beside the AV (finite lateral clearance) but are not on its stretch (opposite way)."""
    s, _ = run(tmp_path, av_and_flow("unmarked-two-way", 400, "west"))
    assert s["humans"] > 0
    assert s["min_lateral_clearance_m"] is not None
    assert 0.0 <= s["min_lateral_clearance_m"] < 9.0
    assert s["human_speed_mps"] is None
    assert s["human_hard_brakes"] == 0
