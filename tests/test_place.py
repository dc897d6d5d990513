"""The place in the observation: derived distances, the goal's direction, horizons in seconds, the period rule."""

import csv
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from controllers.aif import AIFConfig, AIFController
from controllers.aif.behaviour import STAGING, Distances, SpotBehaviour
from controllers.aif.controller import PeriodMismatch
from controllers.mpc import MPPIController
from controllers.place import spot_place
from controllers.predictor import PredictorError, Resampled, load_predictor
from controllers.preference import PreferenceConfig, Scene, in_spot, reward
from controllers.testing import GoalSeekingPredictor, make_observation
from cosim import scenario
from cosim.core.bus import Observation, decode
from cosim.core.dynamics import VehicleParams, make_state, slip_angle, step_one, turning_radius
from cosim.core.errors import UserError
from cosim.recorder import read_bus_log
from networks.geometry import lot_place, parked, parking_lot, vehicle_polygon

P = VehicleParams()
BUILT_IN = parking_lot("built-in", 3)
NARROW = parking_lot("narrow", 4, spot_width=2.5, spot_depth=5.0, aisle_width=7.0)
WIDE = parking_lot("wide", 3, spot_width=4.0, spot_depth=8.0, aisle_width=20.0)
BUILT_IN_10x6 = parking_lot("parking-10x6", 5)
"""parking-10x6's geometry (networks/__init__.py)."""


def _obs(lot, ego, spot="B1", direction="either", dt=0.1):
    return make_observation(lot, ego, lot.spot(spot), [], 0, dt, P, direction=direction)


@pytest.mark.parametrize("lot", [BUILT_IN, NARROW, WIDE], ids=lambda lot: lot.name)
def test_the_place_is_read_from_the_observation(lot):
    sp = spot_place(_obs(lot, make_state(4.0, lot.aisle_y, 0.0, 0.0)))
    s = lot.spot("B1")
    assert (sp.depth, sp.width, sp.aisle) == pytest.approx((s.depth, s.width, lot.aisle_width), abs=1e-9)


def test_distances_change_with_the_lot():
    cfg = AIFConfig()
    r, b = turning_radius(P.max_steer, P), slip_angle(P.max_steer)
    d = {lot.name: Distances.of(cfg, spot_place(_obs(lot, make_state(4.0, lot.aisle_y, 0.0, 0.0))), P.length,
                                P.width, r, b) for lot in (BUILT_IN, NARROW, WIDE)}
    # the built-in lot keeps the fitted values exactly; the turn-in pose a turning radius beyond the staging
    # pose's 3.25 m out of the mouth, or the aisle's far side less the rear's swing (its outer corner 0.9 m
    # behind and 3.6 m aside of the turn's centre, which is R cos β = 2.7 m toward the spot) and 0.6 m;
    # back-in, the front's swing (3.6 m ahead and aside of the turn's centre)
    rear, front = math.hypot(0.9, 3.6) - 2.7, math.hypot(3.6, 3.6) - 2.7
    assert r * math.sin(b) == pytest.approx(1.35) and r * math.cos(b) == pytest.approx(2.7)
    assert d["built-in"] == Distances(2.75, 4.5, 8.0, 3.0, 6.0, r, pytest.approx(r + 3.25), b,
                                      pytest.approx(8.0 - 0.6 - front))
    assert d["narrow"] == Distances(2.5, 3.75, 7.0, 2.5, 5.75, r, pytest.approx(7.0 - 0.6 - rear), b,
                                    pytest.approx(7.0 - 0.6 - front))
    assert d["wide"] == Distances(4.0, 6.0, 20.0, 4.0, 7.25, r, pytest.approx(r + 3.25), b, pytest.approx(r + 3.25))
    # an aisle where the reverse turn would end with the tail in the spot's mouth: no back-in
    tight = parking_lot("tight", 3, spot_width=2.5, spot_depth=5.0, aisle_width=5.5)
    assert Distances.of(cfg, spot_place(_obs(tight, make_state(4.0, tight.aisle_y, 0.0, 0.0))), P.length, P.width,
                        r, b).back_in == 0.0
    # an AV's length moves the staging pose: its near end stays reentry_clearance out of the mouth
    big = Distances.of(cfg, spot_place(_obs(WIDE, make_state(4.0, WIDE.aisle_y, 0.0, 0.0))), 5.0)
    assert big.reentry_distance == pytest.approx(4.0 + 2.5 + cfg.reentry_clearance)
    # a config value overrides the derived one
    assert Distances.of(AIFConfig(reentry_distance=9.0), spot_place(_obs(WIDE, make_state(0, 0, 0, 0))),
                        P.length).reentry_distance == 9.0


@pytest.mark.parametrize("lot", [BUILT_IN, WIDE], ids=lambda lot: lot.name)
def test_an_av_in_the_opposite_row_stages_at_the_derived_pose(lot):
    # an AV in front of T0 (opposite row of B1) heads for the staging pose first, out of B1's mouth
    t0 = lot.spot("T0")
    obs = _obs(lot, make_state(t0.x, t0.y, 0.0, t0.h))
    b = SpotBehaviour(AIFConfig())
    goal = np.asarray(obs.goal)
    stage = b.subgoal(np.asarray(obs.ego), goal, obs)
    assert b.target == STAGING and b.events[-1]["cause"] == "row"
    s = lot.spot("B1")
    expect = s.depth / 2 + P.length / 2 + AIFConfig().reentry_clearance
    assert math.hypot(stage[0] - s.x, stage[1] - s.y) == pytest.approx(expect)
    assert stage[1] > s.y + s.depth / 2  # out in the aisle, not in the spot


def test_horizons_are_seconds():
    assert tuple(AIFConfig().steps(0.1)) == (20, 2, 4)  # the integers of the built-in 0.1 s step
    assert tuple(AIFConfig().steps(0.2)) == (20, 1, 4)  # the same 4 s horizon and 0.8 s re-query
    assert tuple(AIFConfig().steps(0.05)) == (20, 4, 4)
    m = MPPIController(0)
    assert (m.horizon(0.1), m.horizon(0.2)) == (20, 10)
    c = AIFController(0, GoalSeekingPredictor(dt=0.2))
    obs = _obs(BUILT_IN, make_state(4.0, BUILT_IN.aisle_y, 1.0, 0.0), dt=0.2)
    c.reset(obs)
    a = c.act(obs)
    assert a.plan_dt == pytest.approx(0.2) and len(c.plan) == 20  # 20 planning steps of one 0.2 s period


def test_a_predictor_of_a_period_that_does_not_divide_the_runs_is_refused():
    c = AIFController(0, GoalSeekingPredictor(dt=0.1))
    obs = _obs(BUILT_IN, make_state(4.0, BUILT_IN.aisle_y, 1.0, 0.0), dt=0.25)
    c.reset(obs)
    with pytest.raises(PeriodMismatch, match=r"0\.1 s.*0\.25 s.*not an integer multiple") as e:
        c.act(obs)
    assert isinstance(e.value, UserError) and "\n" not in str(e.value)


def test_a_predictor_runs_resampled_at_a_multiple_of_its_period():
    pred = load_predictor()
    r = Resampled(pred, 0.2)
    assert (r.k, r.dt) == (2, pytest.approx(0.2))
    # the action distribution is the predictor's (held over the period), the noise that of two periods
    s, g = np.array([[4.0, 10.0, 1.0, 0.0, 0.0]]), np.array([[8.0, 2.75, -math.pi / 2]])
    from controllers.aif.adapter import NumpyPredictor
    m0, s0, n0 = NumpyPredictor(pred).heads(s, g)
    m1, s1, n1 = NumpyPredictor(r).heads(s, g)
    assert np.allclose(m0, m1) and np.allclose(s0, s1) and np.allclose(n1, n0 * math.sqrt(2))
    assert np.allclose(r.state_noise_std.numpy(), pred.state_noise_std.numpy() * math.sqrt(2))
    with pytest.raises(PredictorError, match="0.1 s cannot run at 0.15 s"):
        Resampled(pred, 0.15)
    # the AIF resamples by itself at a 0.2 s step
    c = AIFController(0, pred)
    obs = _obs(BUILT_IN, make_state(4.0, BUILT_IN.aisle_y, 1.0, 0.0), dt=0.2)
    c.reset(obs)
    c.act(obs)
    assert isinstance(c.pred.pred, Resampled) and c.pred.pred.k == 2


@pytest.mark.slow
@pytest.mark.parametrize("direction", ["either", "forward"])
def test_the_aif_parks_at_a_0_2_s_step_with_the_0_1_s_predictor(direction):
    from controllers.testing import run_episode
    s = NARROW.spot("B1")
    ctrl = AIFController(1, load_predictor())
    r = run_episode(ctrl, NARROW, make_state(14.0, NARROW.aisle_y, 0.0, 0.0), s, [NARROW.spot("B0"),
                    NARROW.spot("B2")], steps=300, dt=0.2, direction=direction)
    assert r.parked and not r.collided
    assert parked(*r.states[-1][[0, 1, 4]], 0.0, (s.x, s.y, s.h), direction)


def _quarter_turn(pose, back, steer):
    """The bicycle model from ``pose`` at full lock ``steer`` until its heading has turned 90°: end, footprints."""
    state = make_state(pose[0], pose[1], -1.0 if back else 1.0, pose[2])
    polys = []
    while abs(math.remainder(state[4] - pose[2], math.tau)) < math.pi / 2 - 1e-3:
        state = step_one(state, (0.0, steer), P, 0.005)
        polys.append(vehicle_polygon(state[0], state[1], state[4], P.length, P.width))
    return state, polys


def _turn_in(lot, x, h, direction):
    obs = _obs(lot, make_state(x, lot.aisle_y, 0.0, h), direction=direction)
    b = SpotBehaviour(AIFConfig())
    stage = b.subgoal(np.asarray(obs.ego), np.asarray(obs.goal), obs)
    return b, stage


@pytest.mark.parametrize("direction, ahead, back", [("forward", 6.0, False), ("forward", -6.0, False),
                                                     ("either", 6.0, False), ("either", 1.0, True),
                                                     ("either", -1.0, True), ("either", -6.0, True),
                                                     ("reverse", 6.0, True), ("reverse", -6.0, True)])
def test_the_turn_in_pose_is_a_quarter_turn_from_the_spots_axis(direction, ahead, back):
    # an AV in the narrow aisle facing along it, ``ahead`` metres before the spot's axis the way it faces:
    # nose-in it heads for the front-in pose; tail-in for the back-in one; either way round for the one it
    # reaches driving on (back-in past the axis, front-in before it), or the nearer one behind it
    s = NARROW.spot("B1")
    mouth, far = s.y + s.depth / 2, s.y + s.depth / 2 + NARROW.aisle_width
    for h in (0.0, math.pi):
        e = 1.0 if h == 0.0 else -1.0
        b, stage = _turn_in(NARROW, s.x - e * ahead, h, direction)
        assert b.target == STAGING and b.events[-1]["cause"] == "turn_in"
        assert math.cos(stage[2] - h) == pytest.approx(1.0)  # facing along the aisle, the way the AV faces
        assert (stage[0] - s.x) * e > 0 if back else (stage[0] - s.x) * e < 0  # past or before the axis
        # the bicycle model at full lock (toward the spot's side) from it: a quarter turn ends on the axis,
        # facing the aisle (back-in) or the spot, its near end out of the mouth; the footprint clear of the
        # neighbours' parked cars and pref.margin short of the aisle's far side
        end, polys = _quarter_turn(stage, back, -e * P.max_steer)
        assert end[0] == pytest.approx(s.x, abs=0.02)
        assert math.cos(end[4] - s.h) == pytest.approx(-1.0 if back else 1.0, abs=1e-5)
        assert end[1] - P.length / 2 > mouth if back else end[1] > mouth
        cars = [vehicle_polygon(n.x, n.y, n.h, P.length, P.width) for n in map(NARROW.spot, ("B0", "B2"))]
        assert not any(p.intersects(c) for p in polys for c in cars)
        assert max(p.bounds[3] for p in polys) <= far - AIFConfig().pref.margin + 0.01  # Euler steps


@pytest.mark.parametrize("lot", [BUILT_IN, BUILT_IN_10x6, WIDE, NARROW], ids=lambda lot: lot.name)
@pytest.mark.parametrize("direction", ["either", "forward", "reverse"])
def test_no_turn_in_off_a_wide_aisle_or_facing_the_spot(lot, direction):
    # the built-in lots' 8 m aisle and wider ones have room to turn onto the axis: no turn-in pose; nor in
    # the narrow aisle for an AV already facing the way it ends (either way round for ``either``)
    s = lot.spot("B1")
    headings = {"either": (s.h, s.h + math.pi), "forward": (s.h,), "reverse": (s.h + math.pi,)}[direction]
    for h in headings + ((0.0, math.pi) if lot is not NARROW else ()):
        for ahead in (-6.0, 1.0, 6.0):
            b, _ = _turn_in(lot, s.x + ahead, h, direction)
            assert b.target != STAGING


@pytest.mark.parametrize("direction", ["either", "forward", "reverse"])
def test_no_turn_in_where_the_quarter_turn_ends_in_the_mouth(direction):
    # a 5.5 m aisle: from the far side the forward quarter turn ends with the centre 0.16 m inside the
    # mouth, the reverse one with the tail in it: no turn-in pose
    tight = parking_lot("tight", 3, spot_width=2.5, spot_depth=5.0, aisle_width=5.5)
    d = Distances.of(AIFConfig(), spot_place(_obs(tight, make_state(4.0, tight.aisle_y, 0.0, 0.0))), P.length,
                     P.width, turning_radius(P.max_steer, P), slip_angle(P.max_steer))
    assert d.turn_in < SpotBehaviour._turn(d)[1] and d.back_in == 0.0
    b, _ = _turn_in(tight, tight.spot("B1").x - 6.0, 0.0, direction)
    assert b.target != STAGING


@pytest.mark.parametrize("gain, turns_in", [(1.0, False), (0.8, True), (0.6, False)])
def test_the_turn_in_pose_is_laid_out_for_the_estimated_steering_gain(gain, turns_in):
    # the built-in 8 m aisle: room to turn onto the axis at full lock; at 0.8 of it the turn needs the
    # aisle's far side (a turn-in pose, the quarter turn at 0.8 x max_steer ends on the axis out of the
    # mouth; 6 m before the axis the front-in pose is out of reach, the back-in one past it); at 0.6 a
    # quarter turn from anywhere in the aisle ends inside the mouth, and the reverse one with the tail in
    # it: none
    s = BUILT_IN.spot("B1")
    obs = _obs(BUILT_IN, make_state(s.x - 6.0, BUILT_IN.aisle_y, 0.0, 0.0), direction="either")
    b = SpotBehaviour(AIFConfig())
    stage = b.subgoal(np.asarray(obs.ego), np.asarray(obs.goal), obs, steer_gain=gain)
    assert (b.target == STAGING) == turns_in
    if turns_in:
        assert b._back and stage[0] > s.x
        end, _ = _quarter_turn(stage, True, -gain * P.max_steer)
        assert end[0] == pytest.approx(s.x, abs=0.02) and end[1] - P.length / 2 > s.y + s.depth / 2
        assert math.cos(end[4] - s.h) == pytest.approx(-1.0, abs=1e-5)


def _turn_onto_axis(state, target, steer, back):
    """The bicycle model at rest from ``state`` at ``steer``, in reverse if ``back``, until heading ``target``."""
    state = make_state(state[0], state[1], -1.0 if back else 1.0, state[4])
    for _ in range(20000):
        e = math.remainder(state[4] - target, math.tau)
        nxt = step_one(state, (0.0, steer), P, 0.002)
        if abs(math.remainder(nxt[4] - target, math.tau)) > abs(e):
            return state
        state = nxt
    raise AssertionError("the turn does not reach the heading")


@pytest.mark.parametrize("short, psi", [(0.3, 0.0), (-0.2, 0.0), (0.0, 5.0), (0.1, -4.0)])
def test_at_a_turn_in_pose_the_av_heads_for_the_start_its_heading_needs(short, psi):
    # at rest within reach of the back-in pose, ``short`` metres toward the axis and ``psi`` degrees off
    # along the aisle: the full-lock turn from there ends off the axis by more than the spot's slack allows;
    # the pose planned toward lies along the aisle where the same turn from the AV's heading ends on it,
    # and an error along the aisle there weighs pref.lateral times one across it
    s = NARROW.spot("B1")
    b, stage = _turn_in(NARROW, s.x - 1.0, 0.0, "either")
    assert b._back and stage[0] > s.x
    ego = make_state(stage[0] - short, stage[1], 0.0, math.radians(psi))
    obs = make_observation(NARROW, ego, s, [], 5, 0.1, P, direction="either")
    goal = np.asarray(obs.goal)
    sub, pref = b.plan_for(np.asarray(ego), goal, obs)
    assert b.target == STAGING and b._turning_in
    target = s.h + math.pi  # the back-in turn ends facing the aisle
    end_here = _turn_onto_axis(ego, target, -P.max_steer, True)
    slack = (s.width - P.width) / 2
    assert abs(end_here[0] - s.x) > slack / 2 or (short, psi) == (0.0, 0.0)
    assert sub[1] == pytest.approx(stage[1]) and sub[2] == pytest.approx(stage[2])
    end = _turn_onto_axis(make_state(sub[0], sub[1], 0.0, ego[4]), target, -P.max_steer, True)
    assert end[0] == pytest.approx(s.x, abs=0.03)
    scene = Scene.from_observation(obs, pref.max_others, 0.2, sub)
    off = np.array([[make_state(sub[0] + 0.3, sub[1], 0.0, sub[2])], [make_state(sub[0], sub[1] + 0.3, 0.0, sub[2])]])
    r_along, r_across = reward(off, np.zeros((2, 1, 2)), np.zeros(2), scene, pref)[:, 0]
    assert r_along < r_across - 0.3 * (AIFConfig().pref.lateral - 1.0) * 0.9


@pytest.mark.parametrize("h, past, out, back", [(math.pi, 0.46, 0.5, False), (math.pi, 3.0, 0.0, True),
                                               (0.0, -2.2, -1.96, True), (0.0, -6.0, -0.5, False)])
def test_either_way_round_the_av_takes_a_turn_in_pose_it_reaches(h, past, out, back):
    # ``past`` metres along its heading beyond the pose it would take by the stopping point alone and
    # ``out`` metres farther from the mouth than it: a pose needs the run of an S-bend at full lock to
    # cross the aisle to it. Just past the back-in pose and beside it, the front-in one behind it; 2.2 m
    # short of the front-in pose and 2 m across, the back-in one ahead
    s = NARROW.spot("B1")
    b0, pose = _turn_in(NARROW, s.x + (1.0 if h else -1.0), h, "either")  # the back-in pose (h = 0: front-in)
    if not h:
        d = Distances.of(AIFConfig(), spot_place(_obs(NARROW, make_state(4.0, NARROW.aisle_y, 0.0, 0.0))),
                         P.length, P.width, turning_radius(P.max_steer, P), slip_angle(P.max_steer))
        pose = SpotBehaviour.turn_in(np.asarray(make_state(s.x - 6.0, NARROW.aisle_y, 0.0, 0.0)),
                                     np.array([s.x, s.y, s.h]), d, False)
    e = math.cos(h)
    ego = make_state(pose[0] + e * past, pose[1] + out, 0.0, h)
    b = SpotBehaviour(AIFConfig())
    obs = make_observation(NARROW, ego, s, [], 0, 0.1, P, direction="either")
    stage = b.subgoal(np.asarray(ego), np.asarray(obs.goal), obs)
    assert b.target == STAGING and b._back == back
    assert (stage[0] - s.x) * e > 0 if back else (stage[0] - s.x) * e < 0


TWO_ROWS = parking_lot("two-row", 5, 2.5, 5.0, 7.0)
"""A 2-row lot of 2.5 x 5 m spots off a 7 m aisle."""


@pytest.mark.slow
@pytest.mark.parametrize("spot, taken, start", [
    ("B2", ("B1", "B3", "B0", "B4", "T3"), (11.062, 9.647, 0.0)),  # the back-in pose ahead, the turn from its start
    ("B3", ("B2", "B4", "B0", "T0", "T4"), (11.213, 8.427, 0.0)),  # the front-in pose out of reach ahead
])
def test_the_aif_turns_in_off_a_narrow_aisle(spot, taken, start):
    from controllers.testing import run_episode
    ctrl = AIFController(1, load_predictor())
    s = TWO_ROWS.spot(spot)
    r = run_episode(ctrl, TWO_ROWS, make_state(start[0], start[1], 0.0, start[2]), s,
                    [TWO_ROWS.spot(t) for t in taken], steps=600, dt=0.1, seed=1)
    assert r.parked and not r.collided
    assert parked(*r.states[-1][[0, 1, 4]], 0.0, (s.x, s.y, s.h), "either")


@pytest.mark.parametrize("lot", [NARROW, BUILT_IN], ids=lambda lot: lot.name)
def test_the_staging_pose_is_reached_only_lined_up_with_the_spot(lot):
    # the footprint, moved along the spot's axis, within its sides: |y| + L/2 |sin ψ| + W/2 cos ψ <= w/2
    s = lot.spot("B1")
    half = (s.width - P.width) / 2  # the slack on each side
    stage = np.array([s.x, s.y + 6.0, s.h])

    def ok(dy, dpsi, direction="either", flip=False):
        ego = make_state(s.x + dy, stage[1] + 0.3, 0.0, s.h + math.radians(dpsi) + (math.pi if flip else 0.0))
        return SpotBehaviour.lined_up(ego, stage, s.width, P.length, P.width, direction)

    assert ok(0.0, 0.0) and ok(0.95 * half, 0.0) and ok(-0.95 * half, 0.0) and not ok(1.05 * half, 0.0)
    psi = next(a for a in np.arange(0.0, 45.0, 0.05)
               if P.length / 2 * math.sin(math.radians(a)) + P.width / 2 * math.cos(math.radians(a)) > s.width / 2)
    assert ok(0.0, 0.95 * psi) and ok(0.0, -0.95 * psi) and not ok(0.0, psi + 0.1)
    assert not ok(0.55 * half, 0.55 * psi)  # both at once add up
    # the way round: either, facing the spot (forward), facing away (reverse)
    assert ok(0.0, 0.0, flip=True) and ok(0.0, 0.0, direction="forward")
    assert not ok(0.0, 0.0, direction="forward", flip=True)
    assert ok(0.0, 0.0, direction="reverse", flip=True) and not ok(0.0, 0.0, direction="reverse")


def test_a_reentry_does_not_end_reached_askew_off_the_axis():
    # the end of a failed reverse turn off a 7 m aisle: 0.55 m off the axis and 8° askew near the staging
    # pose is within 0.6 m and 10° of it but would enter against a side: the re-entry goes on; lined up
    # it ends reached
    s = NARROW.spot("B1")
    t0 = NARROW.spot("T0")
    b = SpotBehaviour(AIFConfig())
    obs = _obs(NARROW, make_state(t0.x, t0.y, 0.0, t0.h))
    stage = b.subgoal(np.asarray(obs.ego), np.asarray(obs.goal), obs)
    assert b.target == STAGING and stage[0] == pytest.approx(s.x)
    for ego, reached in ((make_state(s.x - 0.55, stage[1] + 0.2, 0.0, s.h + math.pi + math.radians(8)), False),
                         (make_state(s.x - 0.1, stage[1] + 0.25, 0.0, s.h + math.pi + math.radians(2)), True)):
        obs = make_observation(NARROW, ego, s, [], 10, 0.1, P)
        assert in_spot(ego, stage, *AIFConfig().reentry_reached, np.inf)
        b.subgoal(np.asarray(ego), np.asarray(obs.goal), obs)
        assert (b.target == STAGING) != reached
    assert b.events[-1] == {"kind": "reentry_end", "step": 10, "reached": True}


@pytest.mark.parametrize("direction, ok_fwd, ok_rev", [("either", True, True), ("forward", True, False),
                                                        ("reverse", False, True)])
def test_the_success_test_obeys_the_direction(direction, ok_fwd, ok_rev):
    s = BUILT_IN.spot("B1")
    assert parked(s.x, s.y, s.h, 0.0, (s.x, s.y, s.h), direction) == ok_fwd
    assert parked(s.x, s.y, s.h + math.pi, 0.0, (s.x, s.y, s.h), direction) == ok_rev
    goal = np.array([s.x, s.y, s.h])
    assert in_spot(make_state(s.x, s.y, 0.0, s.h), goal, direction=direction) == ok_fwd
    assert in_spot(make_state(s.x, s.y, 0.0, s.h + math.pi), goal, direction=direction) == ok_rev


@pytest.mark.parametrize("direction", ["either", "forward", "reverse"])
def test_the_heading_term_obeys_the_direction(direction):
    s = BUILT_IN.spot("B1")
    obs = _obs(BUILT_IN, make_state(s.x, s.y, 0.0, s.h), direction=direction)
    scene = Scene.from_observation(obs)
    states = np.array([[make_state(s.x, s.y, 0.0, s.h)], [make_state(s.x, s.y, 0.0, s.h + math.pi)]])
    r = reward(states, np.zeros((2, 1, 2)), np.zeros(2), scene, PreferenceConfig())[:, 0]
    nose_in, tail_in = r
    if direction == "either":
        assert nose_in == pytest.approx(tail_in)
    else:
        assert (nose_in > tail_in + 5.0) if direction == "forward" else (tail_in > nose_in + 5.0)


def test_direction_is_validated(tmp_path):
    text = 'name = "d"\nnetwork = "parking-6x4"\n[[av]]\nid = "av0"\ngoal = "B1"\ndirection = "{}"\n'
    ok = tmp_path / "ok.toml"
    ok.write_text(text.format("reverse"))
    assert scenario.load(ok).avs[0].direction == "reverse"
    bad = tmp_path / "bad.toml"
    bad.write_text(text.format("sideways"))
    with pytest.raises(UserError, match=r"bad\.toml: field 'av\[0\]\.direction' = 'sideways': expected"):
        scenario.load(bad)


def test_the_place_of_a_lot_spot():
    pl = lot_place(BUILT_IN, "B1", "forward")
    s = BUILT_IN.spot("B1")
    (ax, ay), (bx, by) = pl.mouth
    assert ay == pytest.approx(s.y + s.depth / 2) and by == pytest.approx(s.y + s.depth / 2)  # B faces up
    assert abs(bx - ax) == pytest.approx(s.width) and pl.aisle_width == BUILT_IN.aisle_width
    assert pl.direction == "forward" and len(pl.spot) == 4


@pytest.mark.slow
def test_direction_is_obeyed_in_a_run(tmp_path):
    scen = tmp_path / "dir.toml"
    scen.write_text('name = "place-direction"\nnetwork = "parking-6x4"\nseed = 1\nsteps = 600\n\n'
                    '[[av]]\nid = "av0"\ngoal = "B1"\ndirection = "forward"\n\n'
                    '[[av]]\nid = "av1"\ngoal = "T2"\ndirection = "reverse"\n\n'
                    '[[parked]]\nspot = "B0"\n\n[[parked]]\nspot = "T1"\n')
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "cosim", "run", str(scen), "--controller", "aif", "--out", str(out),
                        "--deadline-ms", "1000"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert all(a["reached"] for a in s["avs"]) and s["collisions"] == 0, s["avs"]
    # each AV's observations carry its spot's place and direction
    seen = {}
    for kind, _, _, av, _, payload in read_bus_log(out / "bus.log"):
        if kind == "obs":
            o = decode(payload, Observation)
            seen[av] = (o.place.direction, len(o.place.mouth), o.place.aisle_width)
    assert seen == {"av0": ("forward", 2, 8.0), "av1": ("reverse", 2, 8.0)}
    # the final heading against the spot's axis (aisle → space)
    last = {}
    with open(out / "trajectories.csv") as f:
        for row in csv.DictReader(f):
            last[row["id"]] = float(row["h"])
    for av, spot, want in (("av0", "B1", 0.0), ("av1", "T2", math.pi)):
        axis = BUILT_IN_6x4.spot(spot).h
        dh = abs((last[av] - axis - want + math.pi) % (2 * math.pi) - math.pi)
        assert dh < math.radians(15), (av, math.degrees(dh))


BUILT_IN_6x4 = parking_lot("parking-6x4", 3)
"""parking-6x4's geometry (networks.lot builds it with the defaults, 3 spots a row)."""
