"""Plant mismatch: the action transformation against hand-computed bicycle steps, the scenario fields, and
real runs (libsumo, controllers in their own processes) where the plant differs from the controllers' model."""

import importlib.util
import json
import math
import subprocess
import sys
from dataclasses import asdict

import numpy as np
import pytest

import networks
from cosim import scenario
from cosim.core import bus
from cosim.core.dynamics import VehicleParams, make_state, step_one
from cosim.core.errors import UserError
from cosim.core.mismatch import MISMATCH_FIELDS, Mismatch
from cosim.recorder import read_bus_log
from cosim.run.plant import Plant, plants

_spec = importlib.util.spec_from_file_location("vfe_study", scenario.SCENARIO_DIR.parents[1] / "bench" / "vfe_study.py")
vfe_study = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(vfe_study)

P = VehicleParams()
DT = 0.1
GOOD = 'network = "parking-6x4"\nsteps = 100\n[[av]]\nid = "av0"\ngoal = "B1"\n[[av]]\nid = "av1"\ngoal = "T2"\n'


def bicycle(x, y, v, h, thr, delta, dt=DT, lr=P.wheelbase / 2):
    """One explicit Euler step of the kinematic bicycle model, written out (docs/dynamics.md)."""
    beta = math.atan(0.5 * math.tan(delta))
    h2 = h + v * math.sin(beta) / lr * dt
    v2 = v + thr * dt
    return (x + v * math.cos(h + beta) * dt, y + v * math.sin(h + beta) * dt, v2 * math.cos(h2), v2 * math.sin(h2), h2)


def test_gains_scale_the_action():
    s = make_state(1.0, 2.0, 2.0, 0.3)
    got = Plant(Mismatch(throttle_gain=0.7, steer_gain=0.6)).step(s, (1.0, 0.2), P, DT)
    assert got == pytest.approx(bicycle(1.0, 2.0, 2.0, 0.3, 0.7, 0.12), abs=1e-12)
    # a smaller steering gain turns less for the same command
    nominal = step_one(s, (1.0, 0.2), P, DT)
    assert 0 < got[4] - 0.3 < nominal[4] - 0.3


def test_gain_applies_before_the_actuator_limit():
    s = make_state(0.0, 0.0, 2.0, 0.0)
    # a gain above 1 saturates at the bound; a gain below 1 shrinks even a command beyond the bound
    up = Plant(Mismatch(throttle_gain=2.0, steer_gain=1.5)).effective(s, (4.0, P.max_steer), P, DT)
    assert up == (P.max_accel, P.max_steer)
    down = Plant(Mismatch(throttle_gain=0.5, steer_gain=0.6)).effective(s, (20.0, -2 * P.max_steer), P, DT)
    assert down == (P.max_accel, -P.max_steer)
    assert Plant(Mismatch(steer_gain=0.6)).effective(s, (0.0, P.max_steer), P, DT)[1] == pytest.approx(
        0.6 * P.max_steer)


def test_steer_offset_turns_a_straight_command():
    s = make_state(0.0, 0.0, 3.0, 0.0)
    m = Plant(Mismatch(steer_offset=0.05))
    assert m.step(s, (0.0, 0.0), P, DT) == pytest.approx(bicycle(0, 0, 3.0, 0, 0.0, 0.05), abs=1e-12)
    assert m.effective(s, (0.0, P.max_steer), P, DT)[1] == P.max_steer  # the offset saturates too
    assert m.effective(s, (0.0, -P.max_steer), P, DT)[1] == pytest.approx(-P.max_steer + 0.05)


def test_delay_is_a_fifo_that_starts_braking():
    s = make_state(0.0, 0.0, 0.2, 0.0)  # braking from 0.2 m/s in one step: -2 m/s²
    m = Plant(Mismatch(delay_steps=2))
    cmds = [(1.0, 0.1), (2.0, -0.2), (3.0, 0.3), (-1.0, 0.0)]
    got = [m.effective(s, c, P, DT) for c in cmds]
    assert got[0] == got[1] == pytest.approx((-2.0, 0.0))
    assert got[2:] == cmds[:2]
    # at standstill the braking action is neutral
    rest = Plant(Mismatch(delay_steps=1))
    assert rest.effective(make_state(0, 0, 0.0, 0), (1.0, 0.1), P, DT) == (0.0, 0.0)


def test_drag_decelerates_in_proportion_to_speed():
    m = Plant(Mismatch(drag=0.5))
    for v in (2.0, -2.0):
        s = make_state(0.0, 0.0, v, 0.0)
        assert m.step(s, (0.0, 0.0), P, DT) == pytest.approx(bicycle(0, 0, v, 0, -0.5 * v, 0.0), abs=1e-12)
    # drag adds to full throttle within the actuator bound; full braking plus drag stays at the bound
    s = make_state(0.0, 0.0, 4.0, 0.0)
    assert m.effective(s, (10.0, 0.0), P, DT)[0] == pytest.approx(P.max_accel - 2.0)
    assert m.step(s, (-10.0, 0.0), P, DT) == pytest.approx(bicycle(0, 0, 4.0, 0, -P.max_accel, 0.0), abs=1e-12)


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_plant_tables_parse_and_override(tmp_path):
    text = GOOD.replace('goal = "T2"\n', 'goal = "T2"\n[av.plant]\nsteer_offset = 0.02\ndelay_steps = 3\n')
    text += "[plant]\nthrottle_gain = 0.7\nsteer_gain = 0.6\ndrag = 0.1\n"
    s = scenario.load(write(tmp_path, text), networks.names())
    assert s.plant == Mismatch(throttle_gain=0.7, steer_gain=0.6, drag=0.1)
    assert s.avs[0].plant is None
    assert s.avs[1].plant == Mismatch(0.7, 0.6, 0.02, 3, 0.1)  # [av.plant] over [plant], field by field
    got = plants(s, 100)
    assert got["av0"].mismatch == s.plant and got["av1"].mismatch == s.avs[1].plant
    assert asdict(s)["plant"]["steer_gain"] == 0.6  # config.json's "scenario" is asdict(scenario)


def test_nominal_plant_has_no_transformation(tmp_path):
    s = scenario.load(write(tmp_path, GOOD + "[plant]\nthrottle_gain = 1.0\ndrag = 0\n"), networks.names())
    assert s.plant.nominal and plants(s, 100) == {}
    assert scenario.load("parking-6x4").plant == Mismatch()


@pytest.mark.parametrize("table, field, value", [
    ("[plant]\nsteer_gain = -1.0\n", "plant.steer_gain", "-1.0"),
    ("[plant]\nthrottle_gain = 0\n", "plant.throttle_gain", "0.0"),
    ("[plant]\nsteer_gain = nan\n", "plant.steer_gain", "nan"),
    ("[plant]\nthrottle_gain = inf\n", "plant.throttle_gain", "inf"),
    ("[plant]\nsteer_gain = \"x\"\n", "plant.steer_gain", "'x'"),
    ("[plant]\nsteer_offset = 0.8\n", "plant.steer_offset", "0.8"),
    ("[plant]\nsteer_offset = -1.0\n", "plant.steer_offset", "-1.0"),
    ("[plant]\ndelay_steps = 100\n", "plant.delay_steps", "100"),
    ("[plant]\ndelay_steps = -1\n", "plant.delay_steps", "-1"),
    ("[plant]\ndelay_steps = 1.5\n", "plant.delay_steps", "1.5"),
    ("[plant]\ndrag = -0.1\n", "plant.drag", "-0.1"),
    ("[plant]\ndrag = 10.0\n", "plant.drag", "10.0"),
    ("plant = 3\n", "plant", "3"),
])
def test_bad_plant_values_name_the_field(tmp_path, table, field, value):
    text = table + GOOD if table.startswith("plant =") else GOOD + table
    with pytest.raises(UserError) as e:
        scenario.load(write(tmp_path, text), networks.names())
    assert str(e.value).startswith(f"{tmp_path / 's.toml'}: field '{field}' = {value}: expected ")


def test_bad_av_plant_and_unknown_fields(tmp_path):
    bad = GOOD.replace('goal = "T2"\n', 'goal = "T2"\n[av.plant]\nsteer_gain = -0.5\n')
    with pytest.raises(UserError, match=r"field 'av\[1\]\.plant\.steer_gain' = -0\.5: expected a positive"):
        scenario.load(write(tmp_path, bad), networks.names())
    with pytest.raises(UserError, match=r"unknown field 'plant\.gain'"):
        scenario.load(write(tmp_path, GOOD + "[plant]\ngain = 0.5\n"), networks.names())


def cosim(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "cosim", *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("table, extra, field", [
    ("[plant]\nsteer_gain = -1.0\n", (), "plant.steer_gain"),
    ("[plant]\ndelay_steps = 20\n", ("--steps", "10"), "plant.delay_steps"),  # --steps cuts the run
])
def test_bad_plant_exits_2_with_one_line(tmp_path, table, extra, field):
    f = write(tmp_path, GOOD + table)
    r = cosim("run", str(f), "--out", str(tmp_path / "out"), *extra)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and f"field '{field}'" in r.stderr
    assert not (tmp_path / "out").exists()  # nothing written for bad input


def run(tmp_path, name, text, controller="reference", steps=120, seed=1):
    out = tmp_path / name
    r = cosim("run", str(write(tmp_path, text, f"{name}.toml")), "--controller", controller, "--seed", str(seed),
              "--steps", str(steps), "--out", str(out), "--deadline-ms", "3000")
    assert r.returncode == 0, r.stderr
    return out


def observations(out):
    return [bus.decode(payload, bus.Observation) for kind, *_, payload in read_bus_log(out / "bus.log")
            if kind == "obs"]


def commands(out):
    return {(c.av, c.step): c for c in (bus.decode(payload, bus.Command)
                                         for kind, *_, payload in read_bus_log(out / "bus.log") if kind == "cmd")}


@pytest.mark.slow
def test_run_applies_the_mismatch_and_never_tells_the_controller(tmp_path):
    lot = (scenario.SCENARIO_DIR / "parking-6x4.toml").read_text()
    nominal = run(tmp_path, "nominal", lot)
    mism = run(tmp_path, "mismatch", lot + "\n[plant]\nsteer_gain = 0.6\nthrottle_gain = 0.7\n")
    cfg = json.loads((mism / "config.json").read_text())
    assert cfg["scenario"]["plant"] == asdict(Mismatch(throttle_gain=0.7, steer_gain=0.6))
    assert json.loads((nominal / "config.json").read_text())["scenario"]["plant"] == asdict(Mismatch())
    # the observations carry no mismatch: the same message type, no field of it anywhere in the bytes
    raw = b"".join(payload for kind, *_, payload in read_bus_log(mism / "bus.log") if kind == "obs")
    assert raw and not any(name.encode() in raw for name in ("gain", *MISMATCH_FIELDS))
    obs = observations(mism)
    # the recorded trajectory is the mismatched plant driven by the recorded commands, and for the same
    # command it turns and accelerates less than the controllers' nominal model
    cmds = commands(mism)
    by = {(o.av, o.step): o for o in obs}
    m = Plant(Mismatch(throttle_gain=0.7, steer_gain=0.6))
    turning, checked = 0, 0
    for (av, k), o in by.items():
        nxt, c = by.get((av, k + 1)), cmds.get((av, k))
        if nxt is None or c is None:
            continue
        assert nxt.ego == pytest.approx(m.step(o.ego, (c.throttle, c.steer), P, DT), abs=1e-9)
        nom = step_one(o.ego, (c.throttle, c.steer), P, DT)
        dh, dh_nom = (math.remainder(s[4] - o.ego[4], 2 * math.pi) for s in (nxt.ego, nom))
        if abs(dh_nom) > 1e-3:
            turning += 1
            assert abs(dh) < abs(dh_nom)
        checked += 1
    assert checked > 100 and turning > 10
    # and the run differs from the nominal one
    assert (mism / "trajectories.csv").read_bytes() != (nominal / "trajectories.csv").read_bytes()


def vfe_events(out):
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    return [dict(e["detail"], av=e["av"]) for e in events
            if e["event"] == "controller_event" and isinstance(e.get("detail"), dict)
            and str(e["detail"].get("kind", "")).startswith("vfe_")]


@pytest.mark.slow
def test_aif_triggers_and_refines_toward_the_true_gains(tmp_path):
    """A strong mismatch (both gains 0.4): the AIF's monitor triggers and the refined gains move toward it."""
    lot = (scenario.SCENARIO_DIR / "parking-6x4.toml").read_text()
    out = run(tmp_path, "aif", lot + "\n[plant]\nsteer_gain = 0.4\nthrottle_gain = 0.4\n", controller="aif",
              steps=200)
    ev = vfe_events(out)
    assert any(e["kind"] == "vfe_trigger" for e in ev)
    refined = [e for e in ev if e["kind"] == "vfe_refined"]
    # each refinement is the buffer's MAP: it lowers its VFE; the first, from the nominal model, its z² too
    # (later ones shrink σ with the fit, which can raise the z² of a residual that is already ≈ 0)
    assert refined and refined[0]["z2_after"] < refined[0]["z2_before"]
    assert all(e["vfe_after"] <= e["vfe_before"] + 1e-9 for e in refined), [(e["vfe_before"], e["vfe_after"])
                                                                           for e in refined]
    truth = np.array([0.4, 0.4])
    assert np.array_equal(vfe_study.true_gains(json.loads((out / "config.json").read_text()), "av0"), truth)
    assert (vfe_study.plot(out)).stat().st_size > 10_000  # RUN/vfe.png
    for av in {e["av"] for e in refined}:
        last = np.array([e for e in refined if e["av"] == av][-1]["gains"])
        # closer to the truth than the model's nominal gains of 1, and below 1 in both
        assert np.all(last < 1.0) and np.abs(last - truth).sum() < np.abs(1.0 - truth).sum()


@pytest.mark.slow
def test_aif_triggers_at_steer_06_throttle_07(tmp_path):
    """The gains' score test detects a mismatch the mean z² does not, and the refinement finds the gains."""
    lot = (scenario.SCENARIO_DIR / "parking-6x4.toml").read_text()
    out = run(tmp_path, "aif", lot + "\n[plant]\nsteer_gain = 0.6\nthrottle_gain = 0.7\n", controller="aif",
              steps=200)
    ev = vfe_events(out)
    assert any(e["kind"] == "vfe_trigger" and e["test"] == "score" for e in ev)
    truth = np.array([0.7, 0.6])
    assert {e["av"] for e in ev} == {"av0", "av1"}
    for av in {e["av"] for e in ev}:
        mine = [dict(e, t=e["step"] * DT) for e in ev if e["av"] == av]
        t = vfe_study.time_to_estimate(mine, truth)
        assert t is not None and t <= vfe_study.TARGET_S
        # the first refinement within 2 s of the start, in the decision that triggers it: the AVs start
        # 1-2 m from parked cars, and the plant's wider turning circle closes such a gap in 2-3 s
        first = next(e for e in mine if e["kind"] == "vfe_refined")
        assert first["t"] <= 2.0 and any(e["kind"] == "vfe_trigger" and e["step"] == first["step"] for e in mine)


@pytest.mark.slow
def test_a_variant_without_vfe_never_triggers(tmp_path):
    """``--controller aif:vfe=off`` reaches the controller process: the mismatch that triggers ``aif`` does not."""
    lot = (scenario.SCENARIO_DIR / "parking-6x4.toml").read_text()
    out = run(tmp_path, "aif-novfe", lot + "\n[plant]\nsteer_gain = 0.4\nthrottle_gain = 0.4\n",
              controller="aif:vfe=off", steps=120)
    assert json.loads((out / "config.json").read_text())["controller"] == "aif:vfe=off"
    assert vfe_events(out) == []

def test_study_time_to_estimate_and_levels(tmp_path):
    truth = np.array([0.7, 0.6])
    ev = [{"kind": "vfe_refined", "t": 1.0, "gains": [0.7, 0.6]},  # before any trigger: not counted
          {"kind": "vfe_trigger", "t": 2.0},
          {"kind": "vfe_refined", "t": 3.0, "gains": [0.8, 0.62]},  # throttle 14 % off
          {"kind": "vfe_refined", "t": 6.5, "gains": [0.75, 0.55]}]  # both within 10 %
    assert vfe_study.time_to_estimate(ev, truth) == pytest.approx(4.5)
    assert vfe_study.time_to_estimate(ev[:3], truth) is None
    assert vfe_study.time_to_estimate(ev[:1], truth) is None  # never triggered
    assert vfe_study.level_table("nominal") == {}
    assert vfe_study.level_table("steer_gain=0.6,delay_steps=2") == {"steer_gain": 0.6, "delay_steps": 2}
    f = vfe_study.scenario_file(tmp_path, "parking-6x4", "steer_gain=0.6,throttle_gain=0.7")
    assert "," not in str(f) and scenario.load(f, networks.names()).plant == Mismatch(0.7, 0.6)
