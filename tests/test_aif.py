"""AIF controller: parks with the fake predictor, EFE used as designed, deterministic, bad input."""

import math

import numpy as np
import pytest

from controllers.aif import AIFConfig, AIFController
from controllers.aif.behaviour import SPOT
from controllers.testing import GoalSeekingPredictor, make_observation, run_episode
from cosim.core.dynamics import VehicleParams, make_state
from networks.geometry import parking_lot

LOT = parking_lot("t", 3)
SPOTS = {s.id: s for s in LOT.spots}


def aif(seed=0, **kw):
    return AIFController(seed, GoalSeekingPredictor(), AIFConfig(**kw))


def test_aif_parks_in_empty_lot():
    # 30 s: the goal-seeking fake's candidates mostly exceed the lot's 3 m/s limit; with the limit at weight 4
    # it parked here in 21.5 s (15.2 s without, 15.7 s at weight 20; the shipped predictor: 6–9 s in the runs)
    r = run_episode(aif(), LOT, make_state(4.0, 9.5, 1.0, 0.0), SPOTS["B1"], [], steps=300)
    assert r.parked and not r.collided


def test_aif_parks_between_cars_deterministically():
    start = make_state(16.0, 10.0, 0.5, math.pi)
    parked = [SPOTS["B0"], SPOTS["B2"]]
    runs = [run_episode(aif(5), LOT, start, SPOTS["B1"], parked, steps=200) for _ in range(2)]
    assert runs[0].parked and not runs[0].collided
    np.testing.assert_array_equal(runs[0].actions, runs[1].actions)
    other = run_episode(aif(6), LOT, start, SPOTS["B1"], parked, steps=200)
    assert not np.array_equal(other.actions, runs[0].actions)  # the seed matters


def test_predictor_is_queried_a_bounded_number_of_times():
    pred = GoalSeekingPredictor()
    c = AIFController(0, pred, AIFConfig(horizon_s=4.0, requery_s=1.0))
    p = VehicleParams()
    obs = make_observation(LOT, make_state(4.0, 9.5, 1.0, 0.0), SPOTS["B1"], [], 0, 0.1, p)
    c.reset(obs)
    c.act(obs)
    assert pred.calls == 4  # ⌈T / requery⌉ batched calls, not one per candidate or per step
    n_prims = 2 * 2 * 3 * (1 + 3)  # 2 speeds × 2 directions × 3 steerings × (held + 3 two-phase)
    # toward a spot: full lock either way then straight, and a creep then at rest, at 4 switch steps (a turn
    # that straightens on the axis does not fit the horizon from 90° off it)
    n_spot = 2 * 2 * (2 + 1) * 4
    assert c.last is not None and c.last.G.shape == (48 + 40 + 2 + n_prims + n_spot,)


def test_avoids_a_car_close_ahead():
    # 3 m/s toward a parked car 1.2 m ahead: the controller must brake (and may swerve), never hit it
    from controllers.preference import Scene, vehicle_clearance
    from cosim.core.bus import Vehicle
    from cosim.core.dynamics import step

    p = VehicleParams()
    s = make_state(8.0, 9.5, 3.0, 0.0)
    cars = [Vehicle("c", "parked", 8.0 + p.length + 1.2, 9.5, 0.0, 0.0, 0.0, p.length, p.width)]
    c = aif()
    for k in range(20):
        obs = make_observation(LOT, s, SPOTS["T2"], cars, k, 0.1, p)
        if k == 0:
            c.reset(obs)
        a = c.act(obs)
        s = step(s, np.array([a.throttle, a.steer]), p, 0.1)
        assert vehicle_clearance(s[None, None], Scene.from_observation(obs))[0, 0, 0] > 0


def test_reentry_subgoal_state_machine():
    c = aif(reentry_after=1.0, reentry_timeout=2.0)
    p = VehicleParams()
    spot = SPOTS["B1"]
    goal = np.array([spot.x, spot.y, spot.h])
    stage = goal - np.array([6.0 * math.cos(spot.h), 6.0 * math.sin(spot.h), 0.0])

    def sub(state, k, kind="spot"):
        obs = make_observation(LOT, state, spot, [], k, 0.1, p, kind)
        return c.behaviour.subgoal(np.asarray(state, float), goal, obs)

    askew = make_state(spot.x + 0.6, spot.y, 0.0, spot.h + 0.6)
    assert all(sub(askew, k) is goal for k in range(10))  # at rest for 0.9 s: not yet
    np.testing.assert_allclose(sub(askew, 10), stage)  # 1 s: head for the staging pose
    assert [e["kind"] for e in c.take_events()] == ["reentry_start"]
    moving = make_state(spot.x, spot.y + 3.0, 1.0, spot.h)
    np.testing.assert_allclose(sub(moving, 11), stage)  # kept until reached
    at_stage = make_state(stage[0] + 0.3, stage[1], 0.8, stage[2] + math.pi)  # reached (axis either way, any speed)
    assert sub(at_stage, 12) is goal
    assert c.take_events() == [{"kind": "reentry_end", "step": 12, "reached": True}]
    # moving near the spot never triggers, nor 4 s at rest far from it; a staging pose is given up after the timeout
    creeping = [make_state(spot.x, spot.y + 2.0 - 0.04 * k, 0.4, spot.h) for k in range(60)]  # 0.4 m/s in
    assert all(sub(creeping[k - 20], k) is goal for k in range(20, 60))
    fidget = [make_state(spot.x + 0.6, spot.y + 0.1 * (k % 3), 0.25 * (-1) ** k, spot.h + 0.6) for k in range(60)]
    assert all(sub(fidget[k - 40], k) is goal for k in range(40, 50))  # getting nowhere, though never at rest
    np.testing.assert_allclose(sub(fidget[10], 50), stage)
    assert sub(at_stage, 51) is goal
    c.take_events()
    far = make_state(spot.x, spot.y + 4.0, 0.0, 0.0)
    assert all(sub(far, k) is goal for k in range(60, 100))
    assert all(sub(askew, k) is goal for k in range(100, 110))
    np.testing.assert_allclose(sub(askew, 110), stage)
    np.testing.assert_allclose(sub(far, 129), stage)
    assert sub(far, 130) is goal and c.take_events()[-1]["reached"] is False
    # at rest far from the spot (4 m): the staging pose after reentry_far_after (8 s), not reentry_after
    assert all(sub(far, k) is goal for k in range(131, 210))
    np.testing.assert_allclose(sub(far, 210), stage)
    # exits (road segments) never re-enter
    assert all(sub(askew, k, "exit") is goal for k in range(200, 240))
    c.reset(make_observation(LOT, askew, spot, [], 0, 0.1, p))
    assert c.behaviour.target == SPOT and all(sub(askew, k) is goal for k in range(300, 310))  # the timer starts again


def test_unstick_state_machine():
    from cosim.core.bus import Vehicle

    p = VehicleParams()
    spot = SPOTS["B1"]
    base = AIFConfig().pref
    other = [Vehicle("av0", "av", 3.0, 9.5, 0.0, 0.0, 0.0, p.length, p.width)]

    def pref(c, state, k, others=(), av="av1", kind="spot"):
        obs = make_observation(LOT, state, spot, list(others), k, 0.1, p, kind, av)
        return c.behaviour.preference(np.asarray(state, float), obs)

    c = aif()
    fidget = [make_state(8.0 + 0.2 * (k % 2), 9.5, 0.3 * (-1) ** k, 0.0) for k in range(200)]
    # no progress for 5 s (fidgeting in place counts): 3 s without the growing margin, then it is back
    assert all(pref(c, fidget[k], k) == base for k in range(50))
    assert all(pref(c, fidget[k], k).other_growth == 0.0 for k in range(50, 80))
    assert pref(c, fidget[80], 80) == base
    assert [e["kind"] for e in c.take_events()] == ["unstick"]
    # the stagger: one AV in view with a smaller id, 2 s more
    c = aif()
    assert all(pref(c, fidget[k], k, other) == base for k in range(70))
    assert pref(c, fidget[70], 70, other).other_growth == 0.0
    # driving on never triggers; nor does standing still on a road segment
    c = aif()
    assert all(pref(c, make_state(0.1 * k, 9.5, 1.0, 0.0), k) == base for k in range(100))
    assert all(pref(c, fidget[k], k, kind="exit") == base for k in range(100))


def test_non_finite_observation_is_rejected():
    p = VehicleParams()
    obs = make_observation(LOT, make_state(4.0, 9.5, 1.0, 0.0), SPOTS["B1"], [], 0, 0.1, p)
    obs = obs.__class__(**{f: getattr(obs, f) for f in obs.__struct_fields__} | {"ego": (math.nan, 9.5, 0, 0, 0)})
    c = aif()
    with pytest.raises(ValueError, match="non-finite"):
        c.act(obs)


def test_the_shared_path_fits_the_bus():
    # the chosen rollout goes out with the command; a horizon longer than the bus takes is cut to MAX_PLAN
    from cosim.core.bus import MAX_PLAN, SCHEMA_VERSION, Command, decode, encode

    p = VehicleParams()
    for horizon in (20, MAX_PLAN + 6):
        c = aif(horizon_s=horizon * 0.2)
        obs = make_observation(LOT, make_state(4.0, 9.5, 1.0, 0.0), SPOTS["B1"], [], 0, 0.1, p)
        c.reset(obs)
        a = c.act(obs)
        assert len(a.plan) == min(horizon, MAX_PLAN) and a.plan_dt == pytest.approx(0.2)
        cmd = Command(SCHEMA_VERSION, "r", 0, 0.0, "av0", a.throttle, a.steer, 1.0, "", (), a.plan, a.plan_dt)
        assert decode(encode(cmd), Command).plan == a.plan


def test_approach_via_the_aisle():
    # the 10-spot lot's rows: B1's neighbour B2 is 3 m to the side, B3 6 m; T1 is across the 8 m aisle
    lot = parking_lot("t5", 5)
    sp = {s.id: s for s in lot.spots}
    p = VehicleParams()
    spot = sp["B1"]
    goal = np.array([spot.x, spot.y, spot.h])
    stage = goal - np.array([6.0 * math.cos(spot.h), 6.0 * math.sin(spot.h), 0.0])

    def first(c, s, kind="spot"):
        state = make_state(s.x, s.y, 1.0, s.h) if hasattr(s, "h") else s
        obs = make_observation(lot, state, spot, [], 0, 0.1, p, kind)
        out = c.behaviour.subgoal(np.asarray(state, float), goal, obs)
        return out, c.take_events()

    for where in (sp["B3"], sp["B4"], sp["T1"], sp["T4"]):  # in the row two spaces away or more, or across
        out, ev = first(aif(), where)
        np.testing.assert_allclose(out, stage)
        assert [(e["kind"], e["cause"]) for e in ev] == [("reentry_start", "row")]
    in_front_of_b4 = make_state(sp["B4"].x, spot.y + 6.0, 1.0, 0.0)
    for where in (sp["B2"], sp["B0"], in_front_of_b4):  # the next space, or the aisle: straight for the spot
        out, ev = first(aif(), where)
        assert out is goal and ev == []
    assert first(aif(approach_row=0.0), sp["B3"])[0] is goal  # off
    assert first(aif(), sp["B3"], "exit")[0] is goal  # road segments: never


def test_default_predictor_raises_naming_the_model_file(monkeypatch, tmp_path):
    # the paper's predictor is never swapped for a fake: a predictor that does not import or load is an error
    import sys

    import controllers.predictor.checkpoint as checkpoint
    from controllers.aif.adapter import MODEL_FILE, PredictorUnavailable, default_predictor
    from controllers.predictor import DEFAULT_MODEL, PredictorError

    assert MODEL_FILE == DEFAULT_MODEL
    with monkeypatch.context() as mp:
        mp.setitem(sys.modules, "controllers.predictor", None)
        with pytest.raises(PredictorUnavailable, match=f"{MODEL_FILE}: .*does not import"):
            AIFController(0)
    missing = tmp_path / "missing.pt"
    monkeypatch.setattr(checkpoint, "DEFAULT_MODEL", missing)
    with pytest.raises(PredictorError, match=f"{missing}: checkpoint file not found"):
        default_predictor()
