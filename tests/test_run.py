"""End-to-end runs: real libsumo, real zenoh, controllers in real separate processes."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import networks

SUMMARY_KEYS = {
    "scenario",
    "controller",
    "seed",
    "steps",
    "sim_time_s",
    "wall_time_s",
    "status",
    "interrupted",
    "files",
    "humans",
    "collisions",
    "fallback_steps",
    "dropped_commands",
    "step_ms",
    "bus_rtt_ms",
    "avs",
}
AV_KEYS = {
    "id",
    "goal",
    "reached",
    "time_to_goal_s",
    "collisions",
    "min_clearance_m",
    "fallback_steps",
    "controller_pid",
}


def cosim(*args, timeout=300):
    r = subprocess.run([sys.executable, "-m", "cosim", *args], capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr
    return r


def run_scenario(tmp_path, name, *extra, steps=300, seed=1):
    out = tmp_path / f"{Path(name).name}-{seed}"  # a scenario path names its file, not a folder beside it
    cosim(
        "run",
        name,
        "--controller",
        "reference",
        "--seed",
        str(seed),
        "--steps",
        str(steps),
        "--out",
        str(out),
        "--deadline-ms",
        "3000",
        *extra,
    )
    return out, json.loads((out / "summary.json").read_text())


def rows(out):
    with open(out / "trajectories.csv", newline="") as f:
        return list(csv.DictReader(f))


def check_common(out, s, n_avs):
    assert SUMMARY_KEYS <= set(s)
    assert not s["interrupted"]
    assert len(s["avs"]) == n_avs and all(AV_KEYS <= set(a) for a in s["avs"])
    pids = {a["controller_pid"] for a in s["avs"]}
    assert None not in pids and os.getpid() not in pids and len(pids) == n_avs  # one process per AV
    assert s["fallback_steps"] == 0 and s["dropped_commands"] == 0
    assert s["bus_rtt_ms"]["p50"] > 0 and s["step_ms"]["p99"] >= s["step_ms"]["p50"]
    assert (out / "trajectories.png").stat().st_size > 10_000
    config = json.loads((out / "config.json").read_text())
    assert config["seed"] == s["seed"]
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    assert events[0]["event"] == "start"
    return events


@pytest.mark.slow
def test_parking_6x4_two_avs_in_separate_processes(tmp_path):
    out, s = run_scenario(tmp_path, "parking-6x4")
    check_common(out, s, 2)
    assert s["humans"] == 0
    assert 0 < s["steps"] <= 300
    r = rows(out)
    assert {x["id"] for x in r} == {"av0", "av1", "parked_B0", "parked_T1"}
    # every step recorded once per vehicle, steps 1..N
    assert sorted({int(x["step"]) for x in r}) == list(range(1, s["steps"] + 1))
    lot = networks.get("parking-6x4").lot
    for x in r:
        if x["kind"] == "parked":  # parked cars sit in their spots the whole run
            spot = lot.spot(x["id"].removeprefix("parked_"))
            assert abs(float(x["x"]) - spot.x) < 0.5 and abs(float(x["y"]) - spot.y) < 0.5
    # the AVs really moved
    av0 = [x for x in r if x["id"] == "av0"]
    assert abs(float(av0[-1]["x"]) - float(av0[0]["x"])) + abs(float(av0[-1]["y"]) - float(av0[0]["y"])) > 1.0


@pytest.mark.slow
def test_parking_10x6_three_avs(tmp_path):
    out, s = run_scenario(tmp_path, "parking-10x6", steps=200)
    check_common(out, s, 3)
    assert {a["goal"] for a in s["avs"]} == {"B1", "T3", "B4"}


@pytest.mark.slow
def test_unmarked_road_mixed_traffic(tmp_path):
    out, s = run_scenario(tmp_path, "unmarked-road", steps=400)
    events = check_common(out, s, 1)
    assert s["humans"] >= 5
    types = {x["id"].split("_")[1] for x in rows(out) if x["kind"] == "human"}
    assert {"car", "truck", "motorcycle"} & types and len(types) >= 2
    assert any(e["event"] == "segment_completed" for e in events)  # the AV drives segment by segment
    av = [x for x in rows(out) if x["id"] == "av0"]
    assert float(av[-1]["x"]) - float(av[0]["x"]) > 100


@pytest.mark.slow
def test_same_seed_same_trajectories(tmp_path):
    a, _ = run_scenario(tmp_path / "a", "parking-6x4", steps=150, seed=4)
    b, _ = run_scenario(tmp_path / "b", "parking-6x4", steps=150, seed=4)
    c, _ = run_scenario(tmp_path / "c", "parking-6x4", steps=150, seed=5)
    ta, tb, tc = ((p / "trajectories.csv").read_bytes() for p in (a, b, c))
    assert ta == tb
    assert ta != tc


@pytest.mark.slow
def test_external_controllers_started_by_hand(tmp_path):
    out = tmp_path / "ext"
    sim = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cosim",
            "run",
            "parking-6x4",
            "--controller",
            "reference",
            "--external",
            "--steps",
            "50",
            "--out",
            str(out),
            "--deadline-ms",
            "3000",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    ctls = []
    try:
        lines = []
        while len(lines) < 2:
            line = sim.stdout.readline()
            assert line, "cosim run ended before printing the controller commands"
            if "cosim controller" in line:
                env_part, cmd = line.strip().split(" cosim ", 1)
                assert env_part.startswith("COSIM_TOKEN=")  # the authority token, handed out by the simulator
                lines.append((env_part.split("=", 1)[1], cmd.split()))
        ctls = [
            subprocess.Popen([sys.executable, "-m", "cosim", *argv], env={**os.environ, "COSIM_TOKEN": tok})
            for tok, argv in lines
        ]
        assert sim.wait(timeout=120) == 0
    finally:
        sim.kill()
        for c in ctls:
            c.wait(timeout=30)
    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == 50 and s["fallback_steps"] == 0
    assert all(c.returncode == 0 for c in ctls)  # they stop by themselves when the simulator leaves


@pytest.mark.slow
def test_ctrl_c_keeps_finished_steps(tmp_path):
    # a run that does not end by itself before the signal: the AV needs minutes of sim time for the 5 km
    # road (an AV leaves a road at its end, and then the run ends)
    out = tmp_path / "int"
    sim = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cosim",
            "run",
            "unmarked-road-long",
            "--controller",
            "reference",
            "--steps",
            "100000",
            "--out",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),  # as a background job starts
    )
    traj = out / "trajectories.csv"
    t0 = time.monotonic()
    while not (traj.exists() and traj.stat().st_size > 20_000):
        assert time.monotonic() - t0 < 120 and sim.poll() is None
        time.sleep(0.05)
    sim.send_signal(signal.SIGINT)
    sim.wait(timeout=60)
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is True
    steps = {int(x["step"]) for x in rows(out)}
    assert s["steps"] >= max(steps) and steps == set(range(1, max(steps) + 1))
    assert "interrupted" in (out / "events.jsonl").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("bad", ["--deadline-ms=0", "--steps=-3"])
def test_bad_flags_exit_2(tmp_path, bad):
    r = subprocess.run(
        [sys.executable, "-m", "cosim", "run", "parking-6x4", bad, "--out", str(tmp_path / "x")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr


@pytest.mark.slow
def test_replay_reproduces_trajectories_byte_for_byte(tmp_path):
    out, s = run_scenario(tmp_path, "parking-6x4", steps=120, seed=7)
    rep = tmp_path / "replayed"
    cosim("replay", str(out), "--out", str(rep))
    assert (rep / "trajectories.csv").read_bytes() == (out / "trajectories.csv").read_bytes()
    r = json.loads((rep / "summary.json").read_text())
    assert r["controller"] == "replay:reference" and r["steps"] == s["steps"]
    assert [a["controller_pid"] for a in r["avs"]] == [None, None]  # no controller ran
    from cosim.recorder import read_bus_log

    kinds = [rec[0] for rec in read_bus_log(out / "bus.log")]
    assert kinds.count("obs") == kinds.count("cmd") >= s["steps"]  # every observation answered and recorded


@pytest.mark.slow
def test_replay_of_a_non_run_folder_is_a_user_error(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "cosim", "replay", str(tmp_path), "--out", str(tmp_path / "x")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "not a run folder" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
@pytest.mark.parametrize(
    "name", ["unmarked-curve", "unmarked-bottleneck", "unmarked-two-way", "parking-busy", "unmarked-road-long"]
)
def test_every_other_builtin_scenario_runs(tmp_path, name):
    """Each remaining built-in runs end to end with its controllers in separate processes."""
    from cosim.scenario import builtin_scenarios, load

    assert name in builtin_scenarios()
    out, s = run_scenario(tmp_path, name, steps=150)
    check_common(out, s, len(load(name).avs))
    assert s["steps"] > 0
    net = networks.get(load(name).network)
    if net.kind == "road":
        assert s["segments_total"] == len(net.segments) * len(s["avs"])
        assert s["av_speed_mps"] > 0


@pytest.mark.slow
def test_process_noise_is_seeded(tmp_path):
    """'Slippery' runs: the plant's noise changes the trajectory, and the same seed reproduces it."""
    base = tmp_path / "n.toml"
    text = 'network = "parking-6x4"\nsteps = 60\n[[av]]\nid = "av0"\ngoal = "B1"\n'
    base.write_text(text)
    noisy = tmp_path / "noisy.toml"
    noisy.write_text("process_noise = [0.02, 0.02, 0.05, 0.05, 0.01]\n" + text)
    a, _ = run_scenario(tmp_path / "a", str(base), steps=60)
    b, _ = run_scenario(tmp_path / "b", str(noisy), steps=60)
    c, _ = run_scenario(tmp_path / "c", str(noisy), steps=60)
    tb = (b / "trajectories.csv").read_bytes()
    assert tb == (c / "trajectories.csv").read_bytes()
    assert tb != (a / "trajectories.csv").read_bytes()


@pytest.mark.slow
def test_sumo_driver_baseline_with_three_avs(tmp_path):
    """--controller sumo: SUMO's driver in every AV's place, no controller processes; AVs that SUMO takes
    off the road's end count as arrived and leave no ghost behind."""
    sc = tmp_path / "r3.toml"
    sc.write_text('network = "unmarked-road"\n' + "".join(f'[[av]]\nid = "av{i}"\ngoal = "exit"\n' for i in range(3)))
    out = tmp_path / "o"
    cosim("run", str(sc), "--controller", "sumo", "--steps", "1500", "--out", str(out))
    s = json.loads((out / "summary.json").read_text())
    assert not s["interrupted"] and "error" not in s
    assert all(a["reached"] and a["controller_pid"] is None for a in s["avs"])
    assert s["segments_completed"] == s["segments_total"] == 30
    assert s["collisions"] == 0 and s["fallback_steps"] == 0
