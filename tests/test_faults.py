"""Controller faults and hostile commands against a real run: killed, hung, restarted, intruder."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from cosim.core import bus

ROAD_2AV = """
network = "unmarked-road"
[[av]]
id = "av0"
goal = "exit"
[[av]]
id = "av1"
goal = "exit"
[[flow]]
type = "car"
route = "west"
vehs_per_hour = 300
"""


def start_run(tmp_path, *extra, steps=300, deadline=200, scenario=None, run_id="fault"):
    """A run whose AVs cannot finish early: two AVs on 1 km of road take ~670 steps."""
    if scenario is None:
        scenario = tmp_path / "road2.toml"
        scenario.write_text(ROAD_2AV)
    out = tmp_path / "run"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cosim",
            "run",
            str(scenario),
            "--controller",
            "reference",
            "--steps",
            str(steps),
            "--out",
            str(out),
            "--deadline-ms",
            str(deadline),
            "--run-id",
            run_id,
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    return p, out


def steps_done(out):
    t = out / "trajectories.csv"
    if not t.exists():
        return 0
    lines = t.read_text().splitlines()
    return int(lines[-1].split(",")[0]) if len(lines) > 1 and lines[-1][0].isdigit() else 0


def wait_steps(out, proc, n, timeout=120):
    t0 = time.monotonic()
    while steps_done(out) < n:
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.02)


def controller_pid(run_id, av):
    r = subprocess.run(["pgrep", "-f", f"cosim controller --run {run_id} --av {av} "], capture_output=True, text=True)
    pids = [int(x) for x in r.stdout.split()]
    assert len(pids) == 1, r.stdout
    return pids[0]


def finish(proc, out):
    assert proc.wait(timeout=180) == 0, proc.stderr.read()
    s = json.loads((out / "summary.json").read_text())
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    return s, events


@pytest.mark.slow
def test_killed_controller_gets_fallback_and_restart_takes_over(tmp_path):
    rid = f"kill{os.getpid()}"
    proc, out = start_run(tmp_path, steps=5000, run_id=rid)
    wait_steps(out, proc, 30)
    pid = controller_pid(rid, "av0")
    env = dict(x.split("=", 1) for x in open(f"/proc/{pid}/environ").read().split("\0") if "=" in x)
    os.kill(pid, signal.SIGKILL)
    k_kill = steps_done(out)
    wait_steps(out, proc, k_kill + 40)
    # a restarted controller with the AV's token rejoins and takes over
    again = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cosim",
            "controller",
            "--run",
            rid,
            "--av",
            "av0",
            "--controller",
            "reference",
            "--connect",
            env_connect(out),
        ],
        env={**os.environ, "COSIM_TOKEN": env["COSIM_TOKEN"]},
    )
    t0 = time.monotonic()
    while "controller_joined" not in (out / "events.jsonl").read_text():
        assert time.monotonic() - t0 < 60 and proc.poll() is None
        time.sleep(0.05)
    s, events = finish(proc, out)
    again.wait(timeout=30)
    assert not s["interrupted"]
    assert s["avs"][1]["reached"]  # the other AV drove the whole road meanwhile
    av0, av1 = s["avs"]
    assert av0["fallback_steps"] >= 30  # the AV braked while nobody drove it
    # the other AV never noticed: none of its commands went missing; a controller starved of CPU past the
    # deadline on a loaded 2-core machine (reason "deadline") is timing, not the fault
    av1_fb = [e for e in events if e["event"] == "fallback" and e.get("av") == "av1"]
    assert all(e["reason"] == "deadline" for e in av1_fb) and av1["fallback_steps"] <= 2, av1_fb
    kinds = [(e["event"], e.get("av")) for e in events]
    assert ("controller_lost", "av0") in kinds and ("controller_joined", "av0") in kinds
    lost = next(e["step"] for e in events if e["event"] == "controller_lost")
    joined = next(e["step"] for e in events if e["event"] == "controller_joined")
    fb = [e["step"] for e in events if e["event"] == "fallback" and e.get("av") == "av0"]
    assert min(fb) >= k_kill - 1 and max(fb) <= joined + 1  # fallback only while it was gone
    # while it is gone the AV gets the fallback without waiting for the deadline; after it rejoins, its
    # cold first decision may still miss one deadline (reason "deadline"), which is allowed
    assert all(
        e["reason"] == "no_controller"
        for e in events
        if e["event"] == "fallback" and e.get("av") == "av0" and lost < e["step"] < joined
    )


def env_connect(out):
    cfg = json.loads((out / "config.json").read_text())
    return cfg["bus"]["listen"][0]


@pytest.mark.slow
def test_hung_controller_falls_back_within_one_deadline(tmp_path):
    rid = f"hang{os.getpid()}"
    # enough steps that the run is still going when the controller is stopped, however fast it steps
    proc, out = start_run(tmp_path, steps=600, deadline=100, run_id=rid)
    wait_steps(out, proc, 20)
    pid = controller_pid(rid, "av1")
    os.kill(pid, signal.SIGSTOP)
    t_stop = time.monotonic()
    k0 = steps_done(out)
    wait_steps(out, proc, k0 + 10)
    elapsed = time.monotonic() - t_stop
    os.kill(pid, signal.SIGCONT)
    s, events = finish(proc, out)
    assert s["steps"] == 600
    assert s["avs"][1]["fallback_steps"] >= 8
    # each hung step cost about one deadline, not more
    assert elapsed < 10 * 0.1 * 3 + 2.0
    assert s["avs"][0]["fallback_steps"] == 0


@pytest.mark.slow
def test_intruder_without_token_is_rejected(tmp_path):
    ep = f"tcp/127.0.0.1:{bus.free_tcp_port()}"
    proc, out = start_run(tmp_path, "--listen", ep, steps=200, deadline=500, run_id="intr")
    wait_steps(out, proc, 5)
    with bus.open_session(bus.BusConfig(connect=(ep,))) as s:
        pub = s.declare_publisher(bus.key_cmd("intr", "av0"))
        sent = 0
        while proc.poll() is None and sent < 20000:
            k = steps_done(out)
            for step in range(k, k + 3):  # aim at the current step, with full throttle and lock
                pub.put(bus.encode(bus.Command(bus.SCHEMA_VERSION, "intr", step, 0.0, "av0", 5.0, 0.78, 0.0, "guess")))
                sent += 1
            pub.put(b"\x93garbage")
            time.sleep(0.002)
    s, _ = finish(proc, out)
    assert s["rejected_messages"].get("bad_token", 0) > 10
    assert s["rejected_messages"].get("malformed", 0) > 10
    assert s["fallback_steps"] == 0  # the real controllers kept driving
    assert s["avs"][0]["decision_ms"]["p50"] is not None


@pytest.mark.slow
def test_fallback_sumo_hands_the_av_to_sumos_driver(tmp_path):
    """With --fallback sumo, an AV whose controller died keeps driving the road under SUMO's own model."""
    rid = f"sumofb{os.getpid()}"
    proc, out = start_run(tmp_path, "--fallback", "sumo", steps=400, run_id=rid)
    wait_steps(out, proc, 20)
    os.kill(controller_pid(rid, "av0"), signal.SIGKILL)
    s, events = finish(proc, out)
    fb = [e for e in events if e["event"] == "fallback" and e["av"] == "av0"]
    assert fb and all(e["mode"] == "sumo" for e in fb)
    rows = [x.split(",") for x in (out / "trajectories.csv").read_text().splitlines()[1:]]
    av0 = [(int(r[0]), float(r[4]), float(r[9])) for r in rows if r[2] == "av0"]
    last_steps = [v for k, _, v in av0 if k > fb[-1]["step"] - 50]
    assert min(last_steps) > 2.0  # still moving: SUMO drives it, it did not brake to a stop
    assert av0[-1][1] - av0[0][1] > 150  # and it kept going along the road


@pytest.mark.slow
def test_sumo_failing_mid_run_keeps_steps_and_summary(tmp_path):
    (tmp_path / "bad.rou.xml").write_text(
        '<routes><vehicle id="late" depart="3" departLane="5"><route edges="e0 e1"/></vehicle></routes>\n'
    )
    sc = tmp_path / "fails.toml"
    sc.write_text('route_files = ["bad.rou.xml"]\n' + ROAD_2AV)
    proc, out = start_run(tmp_path, steps=300, scenario=sc)
    assert proc.wait(timeout=120) == 1
    err = proc.stderr.read()
    assert "Traceback" not in err and "departLane" in err and str(out) in err
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and s["interrupted"] is False and "departLane" in s["error"]
    assert 0 < s["steps"] < 300 and steps_done(out) == s["steps"]  # every finished step is on disk
    last = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()[-2:]]
    assert [e["event"] for e in last] == ["fatal", "closed"] and last[1]["status"] == "failed"
    from cosim.recorder import scan_bus_log, verify_run

    assert verify_run(out) == [] and scan_bus_log(out / "bus.log").complete()


def test_a_failure_at_start_up_is_failed_not_interrupted(tmp_path):
    """SUMO rejects the scenario's extra route file before step 0: status failed, 0 steps, exit 1."""
    (tmp_path / "broken.rou.xml").write_text("<routes><vehicle")
    sc = tmp_path / "broken.toml"
    sc.write_text('route_files = ["broken.rou.xml"]\n' + ROAD_2AV)
    proc, out = start_run(tmp_path, steps=50, scenario=sc)
    assert proc.wait(timeout=120) == 1
    err = proc.stderr.read()
    assert "Traceback" not in err and "cosim: fatal:" in err
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and s["interrupted"] is False and s["steps"] == 0 and s["error"]


@pytest.mark.slow
def test_sigterm_writes_summary_and_keeps_steps(tmp_path):
    proc, out = start_run(tmp_path, steps=100000)
    wait_steps(out, proc, 50)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 130
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is True and s["steps"] == steps_done(out) >= 50
    assert not list(out.glob("*.tmp"))  # atomic writes leave no temporaries


def test_a_stop_request_inside_a_held_block_is_raised_when_it_ends():
    """The race the SIGTERM test once lost (rows of step 54 on disk, summary saying 53): a signal that
    arrives while a step is being recorded waits for the block's end; outside one it raises at once."""
    from cosim.run.signals import Interrupts

    it, done = Interrupts(), []
    try:
        with it.held():
            with it.held():  # nested: only the outermost end raises
                it.handler(signal.SIGTERM, None)
                done.append("rows")
            done.append("count")
    except KeyboardInterrupt:
        done.append("raised")
    assert done == ["rows", "count", "raised"] and not it.pending and it.depth == 0
    try:
        it.handler(signal.SIGINT, None)
        raise AssertionError("outside a held block the handler must raise")
    except KeyboardInterrupt:
        pass
    with it.held():  # no signal: nothing raised, and a failing block unwinds the count
        pass
    try:
        with it.held():
            raise ValueError("x")
    except ValueError:
        pass
    assert it.depth == 0


def test_deadline_misses_are_told_on_the_terminal_once(tmp_path):
    scenario = tmp_path / "road2.toml"
    scenario.write_text(ROAD_2AV)
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "cosim", "run", str(scenario), "--controller", "slow", "--steps", "60",
                        "--deadline-ms", "50", "--out", str(out)], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "COSIM_SLOW_EVERY": "3", "COSIM_SLOW_MS": "200"})
    assert r.returncode == 0, r.stderr
    warnings = [line for line in r.stderr.splitlines() if line.startswith("cosim: warning:")]
    assert len(warnings) == 1 and "missed the 50 ms deadline" in warnings[0], r.stderr
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    assert [e["warning"] for e in events if e["event"] == "warning"] == [warnings[0].removeprefix("cosim: warning: ")]
