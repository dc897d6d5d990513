"""The AIF's gap acceptance at junctions (`controllers.aif.junction`): pure logic on made-up crossings.

A 4-way crossroads at the origin, right-hand traffic, 3 m from the centre line: the AV from the south at
(3, -10) heading north. Turning left its goal is the west exit (-10, 3) heading west.
"""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from controllers.aif.junction import (
    SLOWING_DECEL,
    SLOWING_WINDOW,
    Slowing,
    Track,
    must_yield,
    path_of,
    tracks_of,
)
from cosim.core.bus import SCHEMA_VERSION, Observation, Vehicle, VehicleSpec
from cosim.core.dynamics import VehicleParams, make_state

P = VehicleParams()
LEFT = np.array([-10.0, 3.0, math.pi])
STRAIGHT_SOUTH = np.array([-3.0, -10.0, -math.pi / 2])
STRAIGHT_NORTH = np.array([3.0, 10.0, math.pi / 2])


def _ego(x, y, h, v):
    return make_state(x, y, v, h)


def test_a_left_turn_waits_for_an_oncoming_car_coming_straight():
    """The oncoming car's ray is parallel to the AV's heading but crosses the left turn's path."""
    ego = _ego(3.0, -10.0, math.pi / 2, 4.0)
    oncoming = Track.ray(-3.0, 14.0, 0.0, -8.0, 4.5, 1.8)
    assert must_yield(ego, LEFT, [oncoming], P) is not None
    # far away it is no conflict
    assert must_yield(ego, LEFT, [Track.ray(-3.0, 120.0, 0.0, -8.0, 4.5, 1.8)], P) is None


def test_the_gate_looks_for_crossings_only_where_its_tail_reaches_a_junction():
    """The same conflict: none where no junction follows (-1) or the next lies beyond the path's tail."""
    ego = _ego(3.0, -10.0, math.pi / 2, 4.0)
    oncoming = Track.ray(-3.0, 14.0, 0.0, -8.0, 4.5, 1.8)
    assert must_yield(ego, LEFT, [oncoming], P, junction_ahead=0.0) is not None
    assert must_yield(ego, LEFT, [oncoming], P, junction_ahead=2.0) is not None
    assert must_yield(ego, LEFT, [oncoming], P, junction_ahead=-1.0) is None
    assert must_yield(ego, LEFT, [oncoming], P, junction_ahead=200.0) is None


def test_going_straight_does_not_wait_for_an_oncoming_left_turner_before_it_turns():
    ego = _ego(-3.0, 10.0, -math.pi / 2, 4.0)
    turner = Track.ray(3.0, -10.0, 0.0, 4.0, 4.5, 1.8)
    assert must_yield(ego, STRAIGHT_SOUTH, [turner], P) is None


def _left_turn_plan(first):
    """The left turner's plan as a track: north to the middle, then west, 5 m/s."""
    pts = [(3.0, -10.0), (3.0, -5.0), (1.0, 0.0), (-3.0, 2.5), (-8.0, 3.0), (-13.0, 3.0)]
    return Track(np.arange(len(pts), dtype=float), np.array(pts), 4.5, 1.8, True, first)


def test_an_av_waits_for_a_smaller_ids_plan_and_not_for_a_larger_ids_it_can_stop():
    """Seen by the AV going straight south: the left turner's plan crosses its path in about 2 s."""
    ego = _ego(-3.0, 12.0, -math.pi / 2, 3.0)
    assert must_yield(ego, STRAIGHT_SOUTH, [_left_turn_plan(True)], P) is not None
    assert must_yield(ego, STRAIGHT_SOUTH, [_left_turn_plan(False)], P) is None


def test_an_av_waits_for_a_larger_ids_plan_once_it_cannot_stop():
    ego = _ego(-3.0, 12.0, -math.pi / 2, 3.0)
    fast = Track(np.array([0.0, 0.5, 1.0]), np.array([[4.0, -4.0], [0.0, 1.0], [-6.0, 3.0]]), 4.5, 1.8, True,
                 False)  # 13 m/s, 1 m before the conflict: cannot stop short of it
    assert must_yield(ego, STRAIGHT_SOUTH, [fast], P) is not None


def test_a_plan_that_holds_short_of_the_conflict_is_no_conflict():
    ego = _ego(-3.0, 12.0, -math.pi / 2, 3.0)
    waits = Track(np.array([0.0, 1.0, 2.0]), np.array([[3.0, -12.0], [3.0, -10.0], [3.0, -9.5]]), 4.5, 1.8, True)
    assert must_yield(ego, STRAIGHT_SOUTH, [waits], P) is None


def test_time_along_a_track():
    tr = Track(np.array([0.0, 1.0, 3.0]), np.array([[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]]), 4.5, 1.8, True)
    assert tr.time_at(1.0) == 0.5 and tr.time_at(3.0) == 2.0
    assert tr.time_at(-1.0) == -0.5  # behind: the first piece runs on backwards
    assert tr.time_at(5.0) == math.inf  # a plan holds its last point
    ray = Track.ray(0.0, 0.0, 2.0, 0.0, 4.5, 1.8)
    assert math.isclose(ray.time_at(20.0), 10.0)


def test_tracks_of_orders_avs_by_id_and_leaves_out_what_does_not_move():
    spec = VehicleSpec(P.length, P.width, P.wheelbase, P.max_accel, P.max_steer, P.max_speed, P.max_reverse_speed)
    plan = ((3.0, -8.0, 1.57), (3.0, -6.0, 1.57))
    others = (Vehicle("av0", "av", 3.0, -10.0, 0.0, 5.0, math.pi / 2, 4.5, 1.8, plan, 0.2, 0.2),
              Vehicle("av2", "av", -10.0, -3.0, 5.0, 0.0, 0.0, 4.5, 1.8),
              Vehicle("h", "human", 10.0, 3.0, -5.0, 0.0, math.pi, 4.5, 1.8),
              Vehicle("stopped", "human", 20.0, 3.0, 0.0, 0.0, math.pi, 4.5, 1.8),
              Vehicle("p", "parked", 30.0, 3.0, 3.0, 0.0, math.pi, 4.5, 1.8))
    obs = Observation(SCHEMA_VERSION, "t", 0, 0.0, 0.1, "av1", tuple(map(float, _ego(-3, 10, -1.57, 2.0))),
                      tuple(STRAIGHT_SOUTH), "exit", ((-20.0, -20.0), (20.0, -20.0), (20.0, 20.0), (-20.0, 20.0)),
                      others, spec)
    tr = tracks_of(obs)
    assert [(t.held, t.first) for t in tr] == [(False, True), (True, True), (False, False), (False, True)]
    assert tr[1].t[0] == 0.0 and tuple(tr[1].xy[0]) == (3.0, -10.0) and len(tr[1].t) == 3


@pytest.mark.slow
def test_three_avs_cross_a_crossroads_without_touching_each_other(tmp_path):
    """Real libsumo, zenoh and controller processes: `unmarked-crossroads` with the AV from the south turning
    left, a second AV coming straight from the north and a third turning left from the west (the routes of
    studies/junctions/unmarked-crossroads-left.toml). The left turner and the AV coming straight reach the
    conflict together."""
    from cosim.scenario import resolve

    text = resolve("unmarked-crossroads").read_text()
    text += '\n[[av]]\nid = "av1"\ngoal = "exit"\nfrom = "NC"\nto = "CS"\n'
    text += '\n[[av]]\nid = "av2"\ngoal = "exit"\nfrom = "WC"\nto = "CN"\n'
    scen = tmp_path / "crossroads-left-3av.toml"
    scen.write_text(text)
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "cosim", "run", str(scen), "--seed", "1", "--steps", "170",
                        "--deadline-ms", "1000", "--no-plot", "--out", str(out)],
                       capture_output=True, text=True, timeout=150)  # fmt: skip
    assert r.returncode == 0, r.stderr
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    contacts = [e for e in events if e["event"] == "collision"]
    assert contacts == [], contacts
    s = json.loads((out / "summary.json").read_text())
    assert s["fallback_steps"] == 0 and s["segments_completed"] >= 6, s


def test_a_car_that_starts_from_rest_is_as_early_as_it_could_be():
    """A car at walking pace 20 m from the left turn's conflict is 25 s away on its ray, seconds away speeding
    up: the AV waits for it."""
    ego = _ego(3.0, -12.0, math.pi / 2, 4.0)
    starting = Track.ray(-20.0, -3.0, 0.8, 0.0, 4.5, 1.8)  # from the west, heading east
    w = must_yield(ego, LEFT, [starting], P)
    assert w is not None and 1.5 < w[1] < 3.5
    assert must_yield(ego, LEFT, [Track.ray(-100.0, -3.0, 0.8, 0.0, 4.5, 1.8)], P) is None  # too far to matter


def test_soonest_arrival_speeds_up_from_the_speed_now():
    from controllers.aif.junction import soonest

    assert soonest(10.0, 0.0, P) == pytest.approx(math.sqrt(2 * 10.0 / P.max_accel))
    assert soonest(-1.0, 5.0, P) == -math.inf
    assert soonest(100.0, 20.0, P) == pytest.approx(5.0)  # faster than the cap: it keeps its speed


@pytest.mark.parametrize("angle", [90.0, 60.0, 35.0, 120.0, 150.0])
def test_the_stop_position_keeps_the_whole_footprint_out_of_the_band(angle):
    """A rectangle whose centre is ``clear_of`` before a band's line along its axis touches the band's edge."""
    from shapely.geometry import LineString, Polygon

    from controllers.aif.junction import clear_of

    th = math.radians(angle)
    d = clear_of(math.sin(th), 1.4, P.length, P.width)
    hl, hw = P.length / 2, P.width / 2
    car = Polygon([(-d + a, b) for a, b in ((hl, -hw), (hl, hw), (-hl, hw), (-hl, -hw))])  # axis along +x
    line = LineString([(-50 * math.cos(th), -50 * math.sin(th)), (50 * math.cos(th), 50 * math.sin(th))])
    assert car.distance(line) == pytest.approx(1.4, abs=1e-9)
    assert d >= P.length / 2 + 1.4  # never closer than head-on


def test_a_wider_band_stops_the_av_earlier_or_commits_it():
    """The band's spread with the time to the conflict moves the stop position back: an AV that can stop
    short of the car's own band cannot stop short of the band widened by 2 s of spread, and drives on."""
    car = Track.ray(-20.0, 3.0, 8.0, 0.0, 4.5, 1.8)  # from the west at 8 m/s, ~2.5 s to the conflict
    ego = make_state(3.0, -5.0, 6.0, math.pi / 2)  # 3.6 m of braking, then 0.75 m to the band's edge
    assert must_yield(ego, STRAIGHT_NORTH, [car], P) is not None
    assert must_yield(ego, STRAIGHT_NORTH, [car], P, spread=0.6) is None


def test_a_car_that_brakes_is_not_expected_to_speed_up():
    ego = make_state(3.0, -12.0, 4.0, math.pi / 2)
    braking = Track.ray(-20.0, -3.0, 0.8, 0.0, 4.5, 1.8, decel=1.0)  # 25 s away on its ray
    assert must_yield(ego, LEFT, [braking], P) is None


def test_a_car_that_brakes_to_stop_short_of_the_conflict_is_no_conflict():
    """From the west at 10 m/s, 20 m before the AV's way: braking at 4 m/s² it stops 12.5 m on, short of
    the AV's band; braking at 1.5 m/s² it would stop 33 m on, past it: the AV waits for it as for one at
    constant speed."""
    ego = make_state(3.0, -8.0, 0.0, math.pi / 2)
    assert must_yield(ego, STRAIGHT_NORTH, [Track.ray(-20.0, -3.0, 10.0, 0.0, 4.5, 1.8)], P) is not None
    assert must_yield(ego, STRAIGHT_NORTH, [Track.ray(-20.0, -3.0, 10.0, 0.0, 4.5, 1.8, decel=1.5)], P) is not None
    assert must_yield(ego, STRAIGHT_NORTH, [Track.ray(-20.0, -3.0, 10.0, 0.0, 4.5, 1.8, decel=4.0)], P) is None


def test_a_braking_ray_stops_where_its_speed_runs_out():
    ray = Track.ray(0.0, 0.0, 10.0, 0.0, 4.5, 1.8, decel=4.0)
    assert ray.time_at(8.0) == pytest.approx(1.0)  # 10 t - 2 t² = 8 m after 1 s
    assert ray.time_at(12.6) == math.inf  # it stops after 12.5 m
    assert ray.time_at(-2.0) == pytest.approx(-0.2)  # behind it: its tail at the speed now


def _obs(others, av="av0"):
    spec = VehicleSpec(P.length, P.width, P.wheelbase, P.max_accel, P.max_steer, P.max_speed, P.max_reverse_speed)
    return Observation(SCHEMA_VERSION, "t", 0, 0.0, 0.1, av, tuple(map(float, _ego(3, -10, math.pi / 2, 2.0))),
                       tuple(LEFT), "exit", ((-20.0, -20.0), (20.0, -20.0), (20.0, 20.0), (-20.0, 20.0)), others, spec)


def test_tracks_of_marks_the_vehicles_that_brake():
    """A vehicle losing speed faster than SLOWING_DECEL brakes on its ray; one lifting off the throttle keeps
    a constant-velocity ray."""
    others = (Vehicle("h1", "human", -20.0, 3.0, 3.0, 0.0, 0.0, 4.5, 1.8),
              Vehicle("h2", "human", 20.0, -3.0, -3.0, 0.0, math.pi, 4.5, 1.8),
              Vehicle("h3", "human", 20.0, 3.0, -3.0, 0.0, math.pi, 4.5, 1.8))
    tr = tracks_of(_obs(others), {"h1": 10.0, "h2": -10.0, "h3": 0.6 * SLOWING_DECEL})
    assert [t.decel for t in tr] == [10.0, 0.0, 0.0]
    assert [t.decel for t in tracks_of(_obs(others))] == [0.0, 0.0, 0.0]


def _moving(t, speeds):
    """An observation at ``t`` [s] of cars heading east at ``speeds`` [m/s] by id."""
    others = tuple(Vehicle(k, "human", -20.0, 3.0, v, 0.0, 0.0, 4.5, 1.8) for k, v in speeds.items())
    return msgspec_replace(_obs(others), t=t)


def msgspec_replace(obs, **kw):
    import msgspec

    return msgspec.structs.replace(obs, **kw)


def test_slowing_reads_a_sustained_loss_of_speed_not_its_wavering():
    """A car whose speed wavers by 0.13 m/s from step to step (1.3 m/s² between two 0.1 s steps) does not
    brake; one losing 2 m/s² for a window does, at that rate; a car first seen now has no rate."""
    slow, dt = Slowing(), 0.1
    for k in range(12):
        rates = slow.update(_moving(k * dt, {"waver": 10.0 - 0.13 * (k % 2), "brakes": 10.0 - 2.0 * k * dt}))
    assert abs(rates["waver"]) <= 0.13 / SLOWING_WINDOW + 1e-9 < SLOWING_DECEL
    assert rates["brakes"] == pytest.approx(2.0)
    assert 1.3 > SLOWING_DECEL  # one step of wavering alone would read as braking
    rates = slow.update(_moving(12 * dt, {"new": 5.0}))
    assert rates == {}


def test_a_slow_av_sees_a_conflict_past_its_exit_it_could_not_stop_short_of_after_it():
    """The AV at 4 m/s, 10 m before its segment's exit (a junction's entry): a car crossing 7 m past the
    exit is beyond the AV's stopping distance plus its length, but the AV's stop short of the car's band
    lies before it: it waits now."""
    ego = _ego(3.0, -20.0, math.pi / 2, 4.0)
    exit_ = np.array([3.0, -10.0, math.pi / 2])
    car = Track.ray(-20.0, -3.0, 8.0, 0.0, 4.5, 1.8)
    assert must_yield(ego, exit_, [car], P) is not None
    assert must_yield(ego, exit_, [Track.ray(-20.0, 12.0, 8.0, 0.0, 4.5, 1.8)], P) is None  # 22 m on: later


def test_the_path_leaves_along_the_heading_and_arrives_along_the_goal():
    """A left turn's path bends out of the chord: it starts north and ends west, its middle metres beyond
    the chord's, where the AV's wheels go."""
    pts = np.array(path_of(3.0, -12.0, math.pi / 2, LEFT, 5.0))
    start, end = pts[1] - pts[0], pts[-2] - pts[-3]
    assert abs(math.atan2(start[1], start[0]) - math.pi / 2) < math.radians(10)
    assert abs(abs(math.atan2(end[1], end[0])) - math.pi) < math.radians(10)
    assert tuple(pts[-1]) == pytest.approx((-15.0, 3.0))
    mid = pts[len(pts) // 2 - 1]
    chord_mid = np.array([(3.0 - 10.0) / 2, (-12.0 + 3.0) / 2])
    assert np.linalg.norm(mid - chord_mid) > 3.0
    # straight on, the path is the line to the goal
    line = np.array(path_of(3.0, -12.0, math.pi / 2, STRAIGHT_NORTH, 0.0))
    assert np.allclose(line[:, 0], 3.0)


def test_a_left_turn_waits_for_a_motorcycle_passing_on_its_left_not_for_its_follower():
    """In a wide lane a motorcycle passes the AV on the inside of its left turn: its ray crosses the turn's
    path. A car right behind the AV going straight on does not: the path leaves along the AV's heading."""
    ego = _ego(3.0, -12.0, math.pi / 2, 1.0)
    assert must_yield(ego, LEFT, [Track.ray(0.5, -16.0, 0.0, 6.0, 2.2, 0.8)], P) is not None
    assert must_yield(ego, LEFT, [Track.ray(3.0, -22.0, 0.0, 6.0, 4.5, 1.8)], P) is None


def test_brake_for_waits_while_a_comfortable_stop_is_still_possible():
    from controllers.aif.junction import COMFORT_DECEL, brake_for

    assert brake_for(60.0, 10.0, P, 0.1) is None  # 60 m ahead at 10 m/s: 15 m of comfortable braking
    thr = brake_for(16.0, 10.0, P, 0.1)
    assert thr is not None and -P.max_accel <= thr < -COMFORT_DECEL + 0.5  # the rate that stops it there
    assert thr == pytest.approx(-10.0**2 / (2 * (16.0 - 10.0 * 0.1 / 2)))
    assert brake_for(5.0, 10.0, P, 0.1) == -P.max_accel  # too close for anything but full braking
    assert brake_for(0.0, 0.05, P, 0.1) == pytest.approx(-0.5)  # it stops within the step, not beyond


@pytest.mark.parametrize("v0", [4.0, 8.0, 13.0])
def test_an_av_that_speeds_up_until_brake_for_says_stops_short_of_the_conflict(v0):
    """A point mass that speeds up at full throttle whenever brake_for says not yet (the planner at its
    worst) stops before the stop position, braking no harder than its bound, and keeps its speed until
    it is within a comfortable stopping distance."""
    from controllers.aif.junction import COMFORT_DECEL, brake_for

    dt, stop, s, v, kept = 0.1, 40.0, 0.0, v0, []
    for _ in range(400):
        thr = brake_for(stop - s, v, P, dt)
        a = P.max_accel if thr is None else thr
        assert a >= -P.max_accel - 1e-9
        if thr is None:
            kept.append(stop - s - v * v / (2 * COMFORT_DECEL))
        v_next = min(max(v + a * dt, 0.0), P.max_speed)
        s += (v + v_next) / 2 * dt
        v = v_next
    assert s <= stop and v == pytest.approx(0.0, abs=1e-6)
    assert stop - s < 0.5  # it stops at the stop position, not metres before it
    assert min(kept) > 0.0  # it drove on only while a comfortable stop was still ahead


@pytest.mark.slow
def test_slowing_tells_sumo_drivers_wavering_from_braking(tmp_path):
    """Real libsumo: SUMO's humans at a crossroads. While a human cruises (within 0.3 m/s of its top speed
    for the whole window) Slowing reads no braking, though one step's loss of speed does somewhere; while
    its speed falls by more than 2 m/s over a second, Slowing reads braking."""
    import csv

    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "cosim", "run", "unmarked-crossroads", "--seed", "3", "--controller",
                        "sumo", "--steps", "300", "--no-plot", "--out", str(out)],
                       capture_output=True, text=True, timeout=150)  # fmt: skip
    assert r.returncode == 0, r.stderr
    by_step: dict[int, dict[str, float]] = {}
    for row in csv.DictReader((out / "trajectories.csv").open()):
        if row["kind"] == "human":
            by_step.setdefault(int(row["step"]), {})[row["id"]] = float(row["speed"])
    steps = sorted(by_step)
    top: dict[str, float] = {}
    for k in steps:
        for i, v in by_step[k].items():
            top[i] = max(top.get(i, 0.0), v)
    slow, n = Slowing(), round(SLOWING_WINDOW / 0.1)
    cruising = braking = one_step = 0
    for j, k in enumerate(steps):
        rates = slow.update(_moving(k * 0.1, by_step[k]))
        if j < 10:
            continue
        window = [by_step[steps[j - m]] for m in range(n + 1)]
        for i, rate in rates.items():
            past = [w.get(i) for w in window]
            if None in past:
                continue
            if min(past) >= top[i] - 0.3 and top[i] > 5.0:
                cruising += 1
                assert rate < SLOWING_DECEL, (k, i, past)
                one_step += (past[1] - past[0]) / 0.1 > SLOWING_DECEL
            if i in by_step[steps[j - 10]] and by_step[steps[j - 10]][i] - past[0] > 2.0 and past[n] - past[0] > 0.5:
                braking += 1
                assert rate > SLOWING_DECEL, (k, i, past)
    assert cruising > 100 and braking > 5 and one_step > 0, (cruising, braking, one_step)


def test_once_it_has_braked_the_av_creeps_up_to_a_stop_that_moves_on():
    """A stop position that moves on in steps as the other's band narrows (its spread shrinks as it comes nearer):
    a point mass that speeds up at full throttle whenever brake_for says not yet rolls toward each new stop
    in spurts, faster than a creep; capped by creep_for once the gate has braked, it rolls on at no more
    than CREEP_SPEED and still never passes the stop."""
    from controllers.aif.junction import CREEP_SPEED, brake_for, creep_for

    def drive(creep):
        dt, s, v, braked, slow, top = 0.1, 0.0, 0.0, False, False, 0.0
        for k in range(300):
            stop = min(34.0, 10.0 + 8.0 * (k // 40))  # every 4 s it moves 8 m on, from 10 m ahead to 34 m
            thr = brake_for(stop - s, v, P, dt)
            if thr is None:
                a = min(P.max_accel, creep_for(v, P, dt)) if creep and braked else P.max_accel
            else:
                a, braked = thr, True
            v_next = min(max(v + a * dt, 0.0), P.max_speed)
            s += (v + v_next) / 2 * dt
            v = v_next
            assert s <= stop + 1e-9
            slow = slow or braked and v <= CREEP_SPEED  # slowed to a creep once it braked
            top = max(top, v) if slow else top
        return top

    assert drive(creep=False) > 2 * CREEP_SPEED
    assert drive(creep=True) <= CREEP_SPEED + 1e-9
    assert creep_for(5.0, P, 0.1) == pytest.approx(-3.4)  # above the creep it slows comfortably
    assert creep_for(0.0, P, 0.1) == P.max_accel
