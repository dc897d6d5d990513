"""Toward a spot: the turn-and-straighten and go-and-stop manoeuvres; the turn-in pose, the turn along its arc."""

import math

import numpy as np
import pytest

from bench.place_check import LOTS, setup
from controllers.aif import AIFConfig, AIFController
from controllers.aif.adapter import NumpyPredictor
from controllers.aif.behaviour import STAGING, Distances, SpotBehaviour
from controllers.aif.candidates import _primitives, aligned_turns, generate, straighten_steps
from controllers.place import spot_place
from controllers.preference import Scene
from controllers.testing import GoalSeekingPredictor, make_observation, run_episode
from cosim.core.dynamics import VehicleParams, make_state, slip_angle, speed_one, step_one, turning_radius
from networks.geometry import parked, parking_lot

P = VehicleParams()
NARROW = parking_lot("narrow", 4, spot_width=2.5, spot_depth=5.0, aisle_width=7.0)
CFG = AIFConfig()
T = CFG.steps(0.1).horizon


def _candidates(goal_kind, ego, cfg=CFG):
    s = NARROW.spot("B1")
    goal = s if goal_kind == "spot" else (NARROW.boundary.bounds[2] - 1.0, NARROW.aisle_y, 0.0)
    obs = make_observation(NARROW, ego, goal, [], 0, 0.1, P, goal_kind=goal_kind)
    st = cfg.steps(0.1)
    scene = Scene.from_observation(obs, 8, st.plan_step * 0.1, np.asarray(obs.goal, dtype=float))
    return generate(np.asarray(obs.ego), np.asarray(obs.goal, dtype=float), scene, P, 0.1, np.zeros((st.horizon, 2)),
                    np.random.default_rng(0), NumpyPredictor(GoalSeekingPredictor()), np.ones(2), np.ones(5), cfg,
                    st.requery), scene


def test_the_switch_steps_are_shares_of_the_horizon():
    # 4 s of 0.2 s steps: 1/8, 1/4, 1/2, 3/4 of it are steps 2, 5, 10, 15 (0.5, 1, 2, 3 s); at 0.2 s control
    # the planning step is 0.2 s as well: the same steps
    assert straighten_steps(CFG, T) == (2, 5, 10, 15)
    assert straighten_steps(CFG, CFG.steps(0.2).horizon) == (2, 5, 10, 15)
    assert straighten_steps(CFG, 1) == ()


def test_turn_and_straighten_and_go_and_stop_profiles():
    base = _primitives(P.max_steer, T, CFG.primitive_speeds, True)
    full = _primitives(P.max_steer, T, CFG.primitive_speeds, True, (1.0,), (5, 10), True)
    np.testing.assert_array_equal(full[: len(base)], base)  # the held and two-phase ones first, unchanged
    extra = full[len(base):]
    # per speed and direction: full lock either way for 5 or 10 steps, then straight; a creep for 5 or 10
    assert len(extra) == 2 * 2 * (2 * 2 + 2)
    turns = [q for q in extra if (q[:, 1] != 0).any()]
    stops = [q for q in extra if (q[:, 1] == 0).all()]
    assert len(turns) == 16 and len(stops) == 8
    for q in turns:
        ts = int(np.argmax(q[:, 1] == 0))
        assert ts in (5, 10) and np.all(np.abs(q[:ts, 1]) == P.max_steer) and np.all(q[ts:, 1] == 0)
        assert np.all(q[:, 0] == q[0, 0]) and q[0, 0] != 0  # one direction, one target speed throughout
    for q in stops:
        ts = int(np.argmax(q[:, 0] == 0))
        assert ts in (5, 10) and np.all(q[:ts, 0] == q[0, 0]) and np.all(q[ts:, 0] == 0)


def test_the_new_manoeuvres_only_toward_a_spot():
    ego = make_state(6.0, NARROW.aisle_y, 0.0, 0.0)
    spot, scene = _candidates("spot", ego)
    road, _ = _candidates("exit", ego)
    base = len(_primitives(P.max_steer, T, CFG.primitive_speeds, True))
    m_road = road.blocks.manoeuvres.stop - road.blocks.manoeuvres.start
    m_spot = spot.blocks.manoeuvres.stop - spot.blocks.manoeuvres.start
    assert m_road == base  # an exit's candidate set is the held and two-phase manoeuvres only
    fixed = 2 * 2 * (2 * len(CFG.straighten_locks) + 1) * len(straighten_steps(CFG, T))
    assert base + fixed <= m_spot <= base + fixed + 2 * 2 * 2 * len(CFG.straighten_locks)
    # and none at all when switched off
    off, _ = _candidates("spot", ego, AIFConfig(straighten_at=()))
    assert off.blocks.manoeuvres.stop - off.blocks.manoeuvres.start == base


@pytest.mark.parametrize("off_deg", [-30.0, 20.0, 75.0])
def test_the_aligned_turn_straightens_on_the_goals_axis(off_deg):
    # an AV at rest `off_deg` off the spot's axis: each aligned manoeuvre's held lock brings the heading onto
    # the axis (either way round) at its switch, within one planning step's turn
    s = NARROW.spot("B1")
    ego = make_state(s.x, NARROW.aisle_y, 0.0, s.h + math.radians(off_deg))
    obs = make_observation(NARROW, ego, s, [], 0, 0.1, P)
    dt = CFG.plan_step_s
    scene = Scene.from_observation(obs, 8, dt, np.asarray(obs.goal, dtype=float))
    rows = aligned_turns(np.asarray(ego), scene, P, 1.0, CFG.primitive_speeds, CFG.straighten_locks, T, dt)
    assert len(rows) >= 2
    step_turn = max(CFG.primitive_speeds) * dt * math.sin(slip_angle(P.max_steer)) / (P.wheelbase / 2)
    for q in rows:
        ts = int(np.argmax(q[:, 1] == 0))
        x = np.asarray(ego, dtype=float)
        for t in range(ts):  # the rollout's speed tracking at the plant's control period
            for _ in range(2):
                thr = float(np.clip((q[t, 0] - speed_one(x)) / 0.5, -P.max_accel, P.max_accel))
                x = step_one(x, (thr, q[t, 1]), P, 0.1)
        err = abs(math.remainder(x[4] - s.h, math.pi))
        assert err <= step_turn + 0.02


def _distances(obs):
    return Distances.of(CFG, spot_place(obs), P.length, P.width, turning_radius(P.max_steer, P),
                        slip_angle(P.max_steer))


@pytest.mark.parametrize("back", [True, False])
def test_the_turn_from_the_turn_in_pose_ends_on_the_axis_and_the_arc_leads_there(back):
    s = NARROW.spot("B1")
    goal = np.array([s.x, s.y, s.h])
    obs = make_observation(NARROW, make_state(s.x - 6.0, NARROW.aisle_y, 0.0, 0.0), s, [], 0, 0.1, P)
    d = _distances(obs)
    pose = SpotBehaviour.turn_in(np.asarray(obs.ego), goal, d, back)
    end = SpotBehaviour.turn_end(make_state(pose[0], pose[1], 0.0, pose[2]), goal, d, back, P.max_accel)
    np.testing.assert_allclose(end[:2], SpotBehaviour.turn_end_pose(goal, d, back)[:2], atol=1e-9)
    assert end[0] == pytest.approx(s.x)
    # 0.3 m short along the aisle the turn ends 0.3 m off the axis, one for one
    short = SpotBehaviour.turn_end(make_state(pose[0] - 0.3, pose[1], 0.0, pose[2]), goal, d, back, P.max_accel)
    assert short[0] - s.x == pytest.approx(-0.3, abs=1e-9)
    # the arc: every pose ahead of the AV lies on the turn's circle, the last one is the turn's end
    centre, start, turn, ahead = SpotBehaviour.arc_of(pose, goal, d, back, 2.4)
    assert ahead == pytest.approx(2.4 / d.turn_radius) and abs(turn) == pytest.approx(math.pi / 2)
    r = math.hypot(*(pose[:2] - centre))
    for frac in (0.0, 0.3, 0.6, 0.9, 1.0):
        th = frac * turn
        c, sn = math.cos(th), math.sin(th)
        rel = pose[:2] - centre
        at = make_state(centre[0] + c * rel[0] - sn * rel[1], centre[1] + sn * rel[0] + c * rel[1], 0.0, pose[2] + th)
        q = SpotBehaviour._along_arc(at, centre, start, turn, ahead)
        assert math.hypot(q[0] - centre[0], q[1] - centre[1]) == pytest.approx(r)
        want = math.copysign(min(abs(th) + ahead, abs(turn)), turn)
        assert math.cos(q[2] - (pose[2] + want)) == pytest.approx(1.0)
    np.testing.assert_allclose(q[:2], end[:2], atol=1e-9)
    assert math.cos(q[2] - end[4]) == pytest.approx(1.0)


def test_the_turn_in_pose_is_reached_only_where_its_turn_ends_near_the_axis():
    # back-in (either, from past the spot): at the pose the turn follows (cause "turn", toward its end on
    # the axis); a third of the slack short along the aisle (past half of it) the pose is not reached yet
    s = NARROW.spot("B1")
    slack = (s.width - P.width) / 2
    for short, reached in ((0.0, True), (0.1 * slack, True), (0.7 * slack, False)):
        b = SpotBehaviour(CFG)
        ego = make_state(s.x + 6.0, NARROW.aisle_y, 0.0, 0.0)
        obs = make_observation(NARROW, ego, s, [], 0, 0.1, P)
        stage = b.subgoal(np.asarray(ego), np.asarray(obs.goal), obs)
        assert b.events[-1]["cause"] == "turn_in" and stage[0] > s.x  # the back-in pose past the axis
        at = make_state(stage[0] - short, stage[1], 0.0, stage[2])
        obs = make_observation(NARROW, at, s, [], 1, 0.1, P)
        sub = b.subgoal(np.asarray(at), np.asarray(obs.goal), obs)
        assert b.target == STAGING
        if reached:
            assert [e["kind"] for e in b.events[-2:]] == ["reentry_end", "reentry_start"]
            assert b.events[-1]["cause"] == "turn"
            assert b.events[-1]["staging"][0] == pytest.approx(s.x)  # its end on the axis
            assert sub[0] < stage[0] and math.cos(sub[2] - stage[2]) < 1.0  # a pose along the turn
        else:
            np.testing.assert_array_equal(sub, stage)


@pytest.mark.slow
def test_a_back_in_that_ended_askew_now_parks():
    # place_check's 1-row 2.5 x 5 m lot, `either`, 0.1 s, seed 3: the shipped predictor turned in from 0.5 m
    # short of the back-in pose and stood askew in the mouth to the end; now it parks, touching nothing
    lot, p, n = LOTS["1 row, 2.5x5 m spots, 7 m aisle"]
    spot, taken, start = setup(lot, p, n, 3)
    r = run_episode(AIFController(3, None, AIFConfig()), lot, start, spot, taken, steps=400, dt=0.1, params=p, seed=3)
    s = r.states[-1]
    assert r.parked and not r.collided and parked(s[0], s[1], s[4], 0.0, (spot.x, spot.y, spot.h), "either")
