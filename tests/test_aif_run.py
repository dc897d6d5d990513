"""AIF with the real predictor: its numpy fast paths, and real `cosim run`s (libsumo, zenoh, one process per AV)."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from controllers.aif import AIFConfig, AIFController, NumpyPredictor  # noqa: E402
from controllers.predictor import ModelConfig, MotionPredictor, load_predictor  # noqa: E402
from controllers.testing import make_observation, parked_cars, run_avs, run_episode  # noqa: E402
from cosim.core.bus import Command, Observation, decode  # noqa: E402
from cosim.core.dynamics import VehicleParams, make_state, rollout  # noqa: E402
from cosim.recorder import read_bus_log  # noqa: E402
from networks.geometry import parking_lot  # noqa: E402

LOT = parking_lot("t", 3)
SPOTS = {s.id: s for s in LOT.spots}
P = VehicleParams()


@pytest.fixture(scope="module")
def pred():
    return load_predictor(None)


@pytest.mark.parametrize("which", ["default", "silu"])
def test_fast_heads_match_the_module(pred, which):
    if which == "silu":  # an encoder with the other activation the fast path knows
        pred = MotionPredictor(P, 0.1, ModelConfig(hidden=32, activation="silu")).eval()
    rng = np.random.default_rng(0)
    s = rng.normal(size=(64, 5)) * np.array([5, 5, 2, 2, 3])
    g = rng.normal(size=(64, 3)) * np.array([5, 5, 3])
    m, sd, n = NumpyPredictor(pred).heads(s, g)
    ts, tg = torch.as_tensor(s, dtype=torch.float32), torch.as_tensor(g, dtype=torch.float32)
    tm, tsd = pred.action_distribution(ts, tg)
    np.testing.assert_allclose(m, tm.numpy(), atol=1e-4)
    np.testing.assert_allclose(sd, tsd.numpy(), atol=1e-4)
    np.testing.assert_allclose(n, pred.noise_std(ts, tg).numpy(), rtol=1e-4)


def _decide(pred, plan_step, ego=(14.0, 9.5, 1.5, 2.5)):
    c = AIFController(0, pred, AIFConfig(horizon_s=2.0 * plan_step, plan_step_s=0.1 * plan_step))
    obs = make_observation(LOT, make_state(*ego), SPOTS["B1"], parked_cars([SPOTS["B0"], SPOTS["T1"]], P), 0, 0.1, P)
    c.reset(obs)
    c.act(obs)
    return c.last_rollout


def test_rollout_is_the_plant_model(pred):
    acts, states = _decide(pred, 1)
    s0 = np.broadcast_to(make_state(14.0, 9.5, 1.5, 2.5), (len(acts), 5))
    np.testing.assert_allclose(states, rollout(s0, acts, P, 0.1), atol=1e-9)


def test_coarse_planning_step_tracks_the_plant(pred):
    # every candidate's planned states vs the plant stepping each action twice at the control period
    acts, states = _decide(pred, 2)
    s0 = np.broadcast_to(make_state(14.0, 9.5, 1.5, 2.5), (len(acts), 5))
    fine = rollout(s0, np.repeat(acts, 2, axis=1), P, 0.1)[:, 1::2]
    err = np.hypot(*(fine[..., :2] - states[..., :2]).transpose(2, 0, 1))
    assert np.median(err[:, -1]) < 0.1 and err.max() < 1.0  # metres after 4 s (full lock at speed: the worst)


def cosim_run(tmp_path, scenario, *extra):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "cosim", "run", str(scenario), "--controller", "aif", "--out", str(out),
                        "--deadline-ms", "1000", *extra], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    return json.loads((out / "summary.json").read_text()), events


def test_reentry_straightens_an_askew_car(pred):
    # av0 at rest in B1, 37° askew, B0 parked beside it (parking-6x4). Planning alone never leaves it
    # within 30 s; with the re-entry the car pulls out to the staging pose and parks.
    lot = parking_lot("parking-6x4", 3)
    sp = {s.id: s for s in lot.spots}
    start = np.array([11.497902, 3.025188, 0.0, 0.0, -2.209035])
    cars = [sp["B0"], sp["T1"], sp["T2"]]
    stuck = run_episode(AIFController(0, pred, AIFConfig(reentry=False)), lot, start, sp["B1"], cars, steps=300)
    assert not stuck.parked and not stuck.collided
    ctrl = AIFController(0, pred)
    fixed = run_episode(ctrl, lot, start, sp["B1"], cars, steps=300)
    assert fixed.parked and not fixed.collided
    kinds = [e["kind"] for e in ctrl.take_events()]
    assert kinds[0] == "reentry_start" and "reentry_end" in kinds
    # it went out toward the staging pose (6 m out on the axis: y = 8.75) before going back in
    assert fixed.states[:, 1].max() > 6.0


def test_staging_pose_is_planned_with_a_plain_distance(pred):
    # av0 at rest in B1, 51° askew, B0 parked beside it (parking-6x4). With
    # the spot's funnel (lateral weight 3) toward the staging pose, backing out at that angle first takes the
    # car off the staging pose's axis and scores worse than standing: it never leaves the space. With the
    # plain distance it pulls out toward the staging pose (y = 8.75) and parks.
    lot = parking_lot("parking-6x4", 3)
    sp = {s.id: s for s in lot.spots}
    start = make_state(11.622, 3.358, 0.0, -2.4)
    cars = [sp["B0"], sp["T1"]]
    funnel = AIFController(0, pred, AIFConfig(reentry_lateral=3.0))
    stuck = run_episode(funnel, lot, start, sp["B1"], cars, steps=300)
    assert not stuck.parked and not stuck.collided and stuck.states[:, 1].max() < 4.5
    assert [e["kind"] for e in funnel.take_events()].count("reentry_start") >= 2
    out = run_episode(AIFController(0, pred), lot, start, sp["B1"], cars, steps=400)
    assert out.parked and not out.collided and out.states[:, 1].max() > 7.5


@pytest.mark.slow
def test_unstick_breaks_a_standoff(pred):
    # parking-10x6: av0 parked in B1; av1 (to T3) and av2 (to B4)
    # face each other in the aisle, each padding the other by the growing margin, and fidget in place for
    # the remaining 70 s. Without the unstick they stay; with it av1 (the smaller id) moves first and all park.
    lot = parking_lot("parking-10x6", 5)
    sp = {s.id: s for s in lot.spots}
    starts = [make_state(10.404, 2.9434, 0.0, 1.5971), make_state(17.426, 9.8237, 0.0, 1.0141),
              make_state(15.639, 13.771, 0.0, -2.183)]
    goals = [sp["B1"], sp["T3"], sp["B4"]]
    cars = [sp["B2"], sp["T0"], sp["T4"]]
    # (av2's centre is 0.3 m into the opposite row: the approach rule, off here, sends it to B4's staging pose
    # first, and there is no standoff)
    neither = AIFConfig(unstick=False, reentry_far_after=math.inf, approach_row=0.0)
    stuck, hit = run_avs([AIFController(i, pred, neither) for i in range(3)], lot, starts, goals, cars, steps=200)
    assert stuck[1] is None and stuck[2] is None and not hit
    # the far re-entry alone (8 s at a standstill away from the spot: the staging pose) lets av1 park too
    far, hit = run_avs([AIFController(i, pred, AIFConfig(unstick=False, approach_row=0.0)) for i in range(3)], lot,
                       starts, goals, cars, steps=200)
    assert far[1] is not None and not hit
    ctrls = [AIFController(i, pred, AIFConfig(approach_row=0.0)) for i in range(3)]
    done, hit = run_avs(ctrls, lot, starts, goals, cars, steps=250)
    assert all(k is not None for k in done) and not hit
    first = [next((e["step"] for e in c.take_events() if e["kind"] == "unstick"), None) for c in ctrls]
    assert first[1] is not None and (first[2] is None or first[2] > first[1])


@pytest.mark.slow
def test_parks_one_av_in_an_empty_lot(tmp_path):
    scen = tmp_path / "one.toml"
    scen.write_text('name = "aif-one"\nnetwork = "parking-6x4"\nseed = 1\nsteps = 300\n\n'
                    '[[av]]\nid = "av0"\ngoal = "B1"\nstart = { x = 4.5, y = 9.5, h = 0.0, speed = 1.0 }\n')
    s, _ = cosim_run(tmp_path, scen)
    (av,) = s["avs"]
    assert av["reached"] and av["collisions"] == 0 and s["fallback_steps"] == 0
    assert av["position_error_m"] <= 0.75 and av["heading_error_deg"] <= 15
    assert av["time_to_goal_s"] < 15
    assert av["decision_ms"]["p50"] < 50  # a loose bound: the machine is shared


@pytest.mark.slow
def test_two_avs_park_without_collisions(tmp_path):
    s, _ = cosim_run(tmp_path, "parking-6x4", "--seed", "3", "--steps", "400")
    assert s["collisions"] == 0 and s["fallback_steps"] == 0
    # av1 parks; with the 64-wide predictor and shared plans av0 ends in B1 out of tolerance on this seed,
    # one of the failures counted in docs/results.md ("Parking experiments")
    assert sum(a["reached"] for a in s["avs"]) >= 1 and all(a["min_clearance_m"] > 0 for a in s["avs"]), s["avs"]
    assert len({a["controller_pid"] for a in s["avs"]}) == 2
    # each controller sends its intended path; the simulator passes it on in the other AV's observation
    cmds, relayed = 0, 0
    for kind, step, _, _, _, payload in read_bus_log(tmp_path / "run" / "bus.log"):
        if kind == "cmd":
            c = decode(payload, Command)
            cmds += bool(c.plan) and c.plan_dt > 0
        elif kind == "obs" and step > 0:
            o = decode(payload, Observation)
            relayed += any(v.kind == "av" and v.plan and v.plan_t0 > o.t - 1e-9 for v in o.others)
    assert cmds > 10 and relayed > 10


@pytest.mark.slow
def test_refinement_events_reach_the_run_log(tmp_path):
    # process noise well above the predictor's Σ: the VFE monitor triggers and refines; both are logged
    scen = tmp_path / "noisy.toml"
    scen.write_text('name = "aif-noisy"\nnetwork = "parking-6x4"\nseed = 2\nsteps = 80\n'
                    'process_noise = [0.1, 0.1, 0.3, 0.3, 0.05]\n\n'
                    '[[av]]\nid = "av0"\ngoal = "T2"\nstart = { x = 4.5, y = 9.5, h = 0.0, speed = 0.0 }\n')
    s, events = cosim_run(tmp_path, scen)
    kinds = [(e.get("detail") or {}).get("kind") for e in events if e["event"] == "controller_event"]
    assert "vfe_trigger" in kinds and "vfe_refined" in kinds, kinds
    assert s["collisions"] == 0 and s["fallback_steps"] == 0  # the first refinement was warmed up
    # same seed, same result through a refinement, whatever the machine's speed: re-made from the recorded
    # observations with the refinement's clock running 3× slow, every decision is the recorded one
    import controllers.aif.vfe as vfe_mod
    from cosim.redecide import redecide

    real = vfe_mod.time.perf_counter
    t0 = real()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(vfe_mod.time, "perf_counter", lambda: t0 + 3.0 * (real() - t0))
        same = [r.identical for r in redecide(tmp_path / "run", "av0")]
    assert len(same) > 50 and all(same), same.count(False)


@pytest.mark.slow
def test_a_spot_is_approached_via_the_aisle(pred):
    # parking-10x6: av0, bound for B1, comes from the right down into the
    # free space B4 at 2.2 m/s, heading for B1 along the row. With the approach rule av0 heads for B1's
    # staging pose in the aisle first, and all three park in 26 s; without it av0 drives along the row
    # toward B2's parked car and parks later, if at all.
    lot = parking_lot("parking-10x6", 5)
    sp = {s.id: s for s in lot.spots}
    starts = [np.array([20.575089, 6.149718, -1.559893, -1.612543, -2.3396]),
              np.array([15.574089, 14.939548, 0.373832, 0.696819, 1.078389]),
              np.array([11.384814, 7.647363, 1.886103, 0.555453, -2.855191])]  # its trajectories.csv, step 40
    goals = [sp["B1"], sp["T3"], sp["B4"]]
    cars = [sp["B2"], sp["T0"], sp["T4"]]
    off = AIFConfig(approach_row=0.0)
    stuck, hit = run_avs([AIFController(5000 + i, pred, off) for i in range(3)], lot, starts, goals, cars, steps=260)
    assert not hit
    ctrls = [AIFController(5000 + i, pred) for i in range(3)]
    done, hit = run_avs(ctrls, lot, starts, goals, cars, steps=260)
    assert all(k is not None for k in done) and not hit
    assert stuck[0] is None or stuck[0] > done[0] + 20  # 2 s or more later without the rule
    first = next(e for e in ctrls[0].take_events() if e["kind"] == "reentry_start")
    assert first["cause"] == "row" and first["step"] < 10
