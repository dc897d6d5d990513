"""EFE terms and the preference on hand-computable cases."""

import dataclasses
import math
from unittest import mock

import numpy as np
import pytest
from references import goal_terms
from shapely.geometry import Point, Polygon

import controllers.preference.clearance as clearance_mod
import controllers.preference.objective as reward_mod
import controllers.preference.scene as scene_mod
from controllers.aif.efe import EFEConfig, ambiguity, expected_free_energy, policy_posterior, propagate_variance, risk
from controllers.base import others_array
from controllers.preference import (
    PreferenceConfig,
    Scene,
    boundary_clearance,
    boundary_edges,
    in_spot,
    vehicle_clearance,
)
from controllers.testing import make_observation, parked_cars
from cosim.core.bus import Vehicle
from cosim.core.dynamics import VehicleParams, make_state, rollout
from networks.geometry import parking_lot

P = VehicleParams()
LOT = parking_lot("t", 3)
SPOTS = {s.id: s for s in LOT.spots}


def scene(ego=(10.5, 9.5, 0.0, 0.0), goal="B1", parked=()):
    obs = make_observation(LOT, make_state(*ego), SPOTS[goal], parked_cars([SPOTS[s] for s in parked], P), 0, 0.1, P)
    return Scene.from_observation(obs)


def test_candidate_toward_goal_has_lower_risk():
    sc = scene(ego=(10.5, 9.5, 0.0, -math.pi / 2))  # in the aisle, facing the spot B1 (below)
    acts = np.zeros((2, 10, 2))
    acts[0, :, 0] = 1.0  # forward: toward the spot
    acts[1, :, 0] = -1.0  # backward: away from it
    s0 = np.broadcast_to(make_state(10.5, 9.5, 0.0, -math.pi / 2), (2, 5))
    states = rollout(s0, acts, P, 0.1)
    r = risk(states, acts, np.zeros(2), sc, PreferenceConfig()).sum(-1)
    assert r[0] < r[1]
    # and per step: the risk of the forward candidate falls as it approaches
    r_t = risk(states[:1], acts[:1], np.zeros(2), sc, PreferenceConfig())[0]
    assert np.all(np.diff(r_t) < 0)


def test_wider_predicted_distribution_has_higher_ambiguity():
    # hand case: unit variances → ½ · 5 · log(2πe)
    assert ambiguity(np.ones(5)) == pytest.approx(2.5 * math.log(2 * math.pi * math.e))
    states = np.broadcast_to(make_state(5.0, 9.5, 2.0, 0.0), (1, 10, 5)).copy()
    steer = np.zeros((1, 10))
    narrow = propagate_variance(states, np.full(5, 0.01**2), 0.1, P.wheelbase, steer)
    wide = propagate_variance(states, np.full(5, 0.1**2), 0.1, P.wheelbase, steer)
    assert np.all(wide > narrow)
    assert np.all(ambiguity(wide) > ambiguity(narrow))
    # variances grow along the horizon, and position variance grows with speed (heading noise)
    assert np.all(np.diff(narrow[0, :, 0]) > 0)
    still = propagate_variance(states * np.array([1, 1, 0, 0, 1]), np.full(5, 0.01**2), 0.1, P.wheelbase, steer)
    assert narrow[0, -1, 1] > still[0, -1, 1]


def test_efe_sums_terms_and_posterior_prefers_low_g():
    sc = scene()
    acts = np.zeros((3, 5, 2))
    acts[1, :, 0] = 2.0
    states = rollout(np.broadcast_to(make_state(10.5, 9.5, 0.0, 0.0), (3, 5)), acts, P, 0.1)
    cfg = EFEConfig(ambiguity=0.1, prior=0.5)
    res = expected_free_energy(states, acts, np.zeros(2), sc, PreferenceConfig(), cfg, np.full(5, 1e-4),
                               prior_nll=np.array([0.0, 1.0, 2.0]))
    np.testing.assert_allclose(res.G, res.risk + 0.1 * res.ambiguity + 0.5 * res.prior)
    q = policy_posterior(res.G, 1.0)
    assert q.sum() == pytest.approx(1.0)
    assert np.argmax(q) == np.argmin(res.G)


def test_vehicle_clearance_hand_cases():
    sc = scene(ego=(10.5, 2.75, 0.0, -math.pi / 2), parked=("B0",))  # B0 centre 3 m to the left
    s = make_state(10.5, 2.75, 0.0, -math.pi / 2)[None, None]
    assert vehicle_clearance(s, sc)[0, 0, 0] == pytest.approx(3.0 - P.width, abs=1e-9)  # side by side: 1.2 m
    s = make_state(8.0, 2.75, 0.0, -math.pi / 2)[None, None]
    assert vehicle_clearance(s, sc)[0, 0, 0] == pytest.approx(0.5 - P.width, abs=1e-9)  # overlap: negative
    s = make_state(7.5, 2.75 + P.length + 1.0, 0.0, math.pi / 2)[None, None]  # nose to nose, 1 m apart
    assert vehicle_clearance(s, sc)[0, 0, 0] == pytest.approx(1.0, abs=1e-9)
    s = make_state(7.5, 9.0, 0.0, 0.0)[None, None]  # crossing the aisle above it, rotated 90°
    assert vehicle_clearance(s, sc)[0, 0, 0] == pytest.approx(9.0 - 0.9 - 2.75 - 2.25, abs=1e-9)


def test_boundary_clearance_convex_and_general():
    sc = scene()
    w, h = LOT.boundary.bounds[2], LOT.boundary.bounds[3]
    s = np.array([make_state(w / 2, h / 2, 0.0, 0.0), make_state(w / 2, 1.0, 0.0, 0.0),
                  make_state(w / 2, 1.0, 0.0, math.pi / 2)])[:, None]
    c = boundary_clearance(s, sc)[:, 0]
    np.testing.assert_allclose(c, [min(h / 2 - 0.9, w / 2 - 2.25), 1.0 - 0.9, 1.0 - 2.25], atol=1e-9)
    # the same numbers from the non-convex code path
    general = Scene(sc.goal, sc.spot, sc.params, sc.dt, sc.others, sc.edges_a, sc.edges_b, False)
    np.testing.assert_allclose(boundary_clearance(s, general)[:, 0], [c[0], 0.1, -1.25], atol=0.2)
    # clockwise input is reoriented; an L-shape is not convex
    a, _, convex = boundary_edges(np.array([(0, 0), (0, 1), (1, 1), (1, 0)], float))
    assert convex and a[1, 0] == 1.0
    assert not boundary_edges(np.array([(0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)], float))[2]


def _footprint(x, y, h):
    """The ego's rectangle at ``(x, y)`` heading ``h`` as a shapely polygon."""
    from shapely.geometry import Polygon

    c, s, hl, hw = math.cos(h), math.sin(h), P.length / 2, P.width / 2
    return Polygon([(x + c * u - s * w, y + s * u + c * w) for u, w in ((hl, -hw), (hl, hw), (-hl, hw), (-hl, -hw))])


# a square lot with a notch poking up from its bottom edge: the notch's tip (10, 3) is a reflex vertex
NOTCHED = np.array([(0, 0), (9, 0), (10, 3), (11, 0), (20, 0), (20, 20), (0, 20)], float)


def test_a_boundary_vertex_inside_the_footprint_is_a_contact():
    a, b, convex = boundary_edges(NOTCHED)
    assert not convex
    sc = Scene(np.zeros(3), True, P, 0.2, np.zeros((0, 7)), a, b, False)
    # every corner inside the lot, the notch's tip 0.4 m deep inside the footprint's lower side
    s = make_state(10.0, 2.5, 0.0, 0.0)
    assert all(Polygon(NOTCHED).covers(Point(q)) for q in _footprint(10.0, 2.5, 0.0).exterior.coords)
    assert boundary_clearance(s[None, None], sc)[0, 0] == pytest.approx(-0.4, abs=1e-12)
    # above the tip: the distance of the two shapes is the tip's to the footprint's side, 0.6 m
    s = make_state(10.0, 4.5, 0.0, 0.0)
    assert boundary_clearance(s[None, None], sc)[0, 0] == pytest.approx(0.6, abs=1e-12)


def test_the_boundary_clearance_is_the_distance_of_the_two_shapes():
    """Footprints inside the notched lot or an L: the distance of the footprint to the boundary (shapely's);
    footprints that overlap the outside: negative."""
    ell = np.array([(0, 0), (20, 0), (20, 10), (10, 10), (10, 20), (0, 20)], float)
    rng = np.random.default_rng(11)
    for verts, centre in ((NOTCHED, (10.0, 3.0)), (ell, (10.0, 10.0))):
        a, b, _ = boundary_edges(verts)
        sc = Scene(np.zeros(3), True, P, 0.2, np.zeros((0, 7)), a, b, False)
        poly = Polygon(verts)
        states = np.array([make_state(centre[0] + rng.normal(0, 3), centre[1] + rng.normal(0, 3), 0.0,
                                      rng.uniform(-math.pi, math.pi)) for _ in range(400)])
        got = boundary_clearance(states, sc)
        inside = 0
        for st, c in zip(states, got, strict=True):
            fp = _footprint(st[0], st[1], st[4])
            if poly.contains(fp):
                inside += 1
                assert c == pytest.approx(fp.exterior.distance(poly.exterior), abs=1e-9)
            else:
                assert c < 0
        assert 50 < inside < 350


def test_a_wall_vertex_inside_the_footprint_is_a_contact():
    """A segment's wall with a bump (the inner corner of a kerb): its vertex inside the footprint's side."""
    right = np.array([(0.0, 0.0), (9.0, 0.0), (10.0, 3.0), (11.0, 0.0), (30.0, 0.0)])
    left = np.array([(30.0, 8.0), (0.0, 8.0)])
    walls = (left[:-1], left[1:], right[:-1], right[1:])
    z = np.zeros((0, 2))
    sc = dataclasses.replace(Scene(np.zeros(3), False, P, 0.2, np.zeros((0, 7)), np.ones((4, 2)), z, False),
                             walls=walls)
    s = np.array([make_state(10.0, 2.5, 0.0, 0.0), make_state(10.0, 4.5, 0.0, 0.0)])[:, None]
    np.testing.assert_allclose(boundary_clearance(s, sc)[:, 0], [-0.4, 0.6], atol=1e-12)


def test_the_wall_clearance_is_the_distance_of_the_footprint_to_the_walls():
    """On a segment with a bump and a narrow post on its walls: footprints on the road are their distance to
    the walls (shapely's), footprints over a wall negative."""
    from shapely.geometry import LineString

    right = np.array([(0.0, 0.0), (9.0, 0.0), (10.0, 3.0), (11.0, 0.0), (20.0, 0.0), (20.2, 2.5), (20.4, 0.0),
                      (40.0, 0.0)])
    left = np.array([(40.0, 8.0), (25.0, 8.0), (22.0, 5.5), (19.0, 8.0), (0.0, 8.0)])
    walls = (left[:-1], left[1:], right[:-1], right[1:])
    z = np.zeros((0, 2))
    sc = dataclasses.replace(Scene(np.zeros(3), False, P, 0.2, np.zeros((0, 7)), np.ones((4, 2)), z, False),
                             walls=walls)
    road, lines = Polygon(np.concatenate([right, left])), (LineString(right), LineString(left))
    rng = np.random.default_rng(12)
    states = np.array([make_state(rng.uniform(6, 34), rng.uniform(0, 8), 0.0, rng.normal(0, 0.8))
                       for _ in range(600)])
    on_road = 0
    for st, c in zip(states, boundary_clearance(states[:, None], sc)[:, 0], strict=True):
        fp = _footprint(st[0], st[1], st[4])
        if road.contains(fp):
            on_road += 1
            assert c == pytest.approx(min(fp.exterior.distance(q) for q in lines), abs=1e-9)
        else:
            assert c < 0
    assert 50 < on_road < 550


def test_spot_heading_either_way_and_success_test():
    sc = scene()
    g = sc.goal
    front = make_state(g[0], g[1], 0.0, g[2])
    back = make_state(g[0], g[1], 0.0, g[2] + math.pi)
    _, e_front, _ = goal_terms(front, sc)
    _, e_back, _ = goal_terms(back, sc)
    assert e_front == pytest.approx(0.0, abs=1e-12) and e_back == pytest.approx(0.0, abs=1e-12)
    assert in_spot(front, g) and in_spot(back, g)
    assert not in_spot(make_state(g[0] + 0.8, g[1], 0.0, g[2]), g)
    assert not in_spot(make_state(g[0], g[1], 0.0, g[2] + math.radians(16)), g)
    assert not in_spot(make_state(g[0], g[1], 0.6, g[2]), g)
    # the funnel: a lateral offset costs k times an offset along the axis
    d_lat, _, _ = goal_terms(make_state(g[0] + 1.0, g[1], 0.0, g[2]), sc, lateral=2.0)
    d_ax, _, _ = goal_terms(make_state(g[0], g[1] + 1.0, 0.0, g[2]), sc, lateral=2.0)
    assert d_lat == pytest.approx(2.0) and d_ax == pytest.approx(1.0)


def _mover(plan=(), plan_t0=0.0, plan_dt=0.0):
    """An AV in the aisle driving +x at 2 m/s, with an optional plan."""
    return Vehicle("av1", "av", 5.0, 9.5, 2.0, 0.0, 0.0, P.length, P.width, plan, plan_t0, plan_dt)


def test_others_follow_their_plans_else_constant_velocity():
    ego = make_state(15.0, 3.0, 0.0, 0.0)
    obs = make_observation(LOT, ego, SPOTS["B1"], [_mover()], 0, 0.1, P)
    x, y, h = dataclasses.replace(Scene.from_observation(obs), dt=0.2).other_poses(3)
    assert np.allclose(x[:, 0], [5.4, 5.8, 6.2]) and np.allclose(y[:, 0], 9.5) and np.allclose(h[:, 0], 0.0)
    # a plan that turns up the aisle (sent at t = -0.1 s, poses every 0.2 s from t = 0.1 s); held after its end
    plan = ((5.2, 9.6, 0.1), (5.5, 10.0, 1.6), (5.7, 10.5, -3.0))
    obs = make_observation(LOT, ego, SPOTS["B1"], [_mover(plan, 0.1, 0.2)], 0, 0.1, P)
    sc = dataclasses.replace(Scene.from_observation(obs), dt=0.2)
    x, y, h = sc.other_poses(4)
    assert np.allclose(x[:, 0], [(5.2 + 5.5) / 2, (5.5 + 5.7) / 2, 5.7, 5.7])
    assert np.allclose(y[:, 0], [9.8, 10.25, 10.5, 10.5])
    assert h[1, 0] == pytest.approx((1.6 - 3.0 + 2 * math.pi) / 2)  # across ±π: unwrapped, no swing through 0
    # the ego waiting where the plan goes is closer to the planned path than to the straight line
    s = np.broadcast_to(make_state(5.7, 13.0, 0.0, 0.0), (1, 4, 5))
    straight = dataclasses.replace(Scene.from_observation(
        make_observation(LOT, ego, SPOTS["B1"], [_mover()], 0, 0.1, P)), dt=0.2)
    assert vehicle_clearance(s, sc)[0, -1, 0] < vehicle_clearance(s, straight)[0, -1, 0]


def test_far_vehicles_are_left_out_exactly():
    # the reach filter drops only others that add exactly nothing: the reward is the same without it
    sc = scene(parked=("B0", "B2", "T0", "T2"))
    rng = np.random.default_rng(3)
    cfg = PreferenceConfig()
    for x0 in (1.0, 8.0, 15.0):
        st = np.c_[rng.uniform(x0, x0 + 4, (60, 2)), rng.normal(0, 1, (60, 2)), rng.uniform(-3, 3, 60)]
        st = st.reshape(6, 10, 5)
        a, pos_std = rng.normal(0, 1, (6, 10, 2)), rng.uniform(0, 0.4, (6, 10))
        kept = clearance_mod.within_reach(st, sc, sc.other_poses(10), 1.0)
        with mock.patch.object(reward_mod, "within_reach", lambda s, c, p, r: np.arange(len(c.others))):
            full = reward_mod.reward(st, a, np.zeros(2), sc, cfg, pos_std)
        assert np.array_equal(reward_mod.reward(st, a, np.zeros(2), sc, cfg, pos_std), full)
        assert len(kept) < 4 or x0 == 8.0  # at the edges of the lot the far row is left out


def test_lot_speed_limit_in_either_direction():
    # Far from the spot (speed term there < 1e-6), same place: 2.9 m/s costs nothing extra,
    # 5 m/s forward or in reverse costs λ_lot (5 - 3)² more; on a road the lot's limit does not apply.
    sc = scene(ego=(3.0, 9.5, 0.0, 0.0))
    cfg = PreferenceConfig()
    states = np.stack([make_state(3.0, 9.5, v, 0.0) for v in (0.0, 2.9, 5.0, -5.0)])[:, None]
    r = reward_mod.reward(states, np.zeros((4, 1, 2)), np.zeros(2), sc, cfg)[:, 0]
    assert r[1] == pytest.approx(r[0], abs=1e-5)
    assert r[2] == pytest.approx(r[0] - cfg.lot_overspeed * 2.0**2, abs=1e-5) and r[3] == pytest.approx(r[2])
    slow = reward_mod.reward(states, np.zeros((4, 1, 2)), np.zeros(2), sc, dataclasses.replace(cfg, lot_speed=6.0))
    assert slow[2, 0] == pytest.approx(r[0], abs=1e-5)
    with pytest.raises(ValueError, match="lot_speed"):
        PreferenceConfig(lot_speed=0.0)


def test_overlapping_a_parked_car_or_leaving_the_lot_is_infeasible():
    # The same overlap costs λ_inf more when the other car is parked (it is where it is) than when it is
    # a human car (only the soft collision penalty: the overlap may be the uncertainty's); so does a
    # footprint outside the lot. On a segment's exit the term does not apply.
    cfg = PreferenceConfig(other_growth=0.0)  # no growing margin: the human car counts as it stands
    s = make_state(SPOTS["B0"].x + 1.0, SPOTS["B0"].y, 0.0, SPOTS["B0"].h)[None, None]
    a = np.zeros((1, 1, 2))
    sc_parked = scene(ego=(3.0, 9.5, 0.0, 0.0), parked=("B0",))
    sc_human = dataclasses.replace(sc_parked, mobile=np.array([True]))
    r_p = reward_mod.reward(s, a, np.zeros(2), sc_parked, cfg)[0, 0]
    r_h = reward_mod.reward(s, a, np.zeros(2), sc_human, cfg)[0, 0]
    assert r_h - r_p == pytest.approx(cfg.infeasible, rel=1e-6)
    off = dataclasses.replace(cfg, infeasible=0.0)
    assert reward_mod.reward(s, a, np.zeros(2), sc_parked, off)[0, 0] == pytest.approx(r_h)
    out = make_state(-1.0, 9.5, 0.0, 0.0)[None, None]  # half outside the lot's left wall
    empty = scene(ego=(3.0, 9.5, 0.0, 0.0))
    def r(sc, c):
        return reward_mod.reward(out, a, np.zeros(2), sc, c)[0, 0]

    assert r(empty, off) - r(empty, cfg) == pytest.approx(cfg.infeasible)
    road = dataclasses.replace(empty, spot=False)
    assert r(road, off) == r(road, cfg)


ROAD = ((600.0, 0.0), (800.0, 0.0), (800.0, -4.5), (600.0, -4.5))


def road_obs(others, ego=(700.0, -2.25, 13.0, 0.0), kind="exit"):
    from cosim.core.bus import SCHEMA_VERSION, Observation, VehicleSpec

    spec = VehicleSpec(P.length, P.width, P.wheelbase, P.max_accel, P.max_steer, P.max_speed, P.max_reverse_speed)
    return Observation(SCHEMA_VERSION, "t", 0, 0.0, 0.1, "av0", tuple(map(float, make_state(*ego))),
                       (800.0, -2.25, 0.0), kind, ROAD, tuple(others), spec)


def test_followers_are_behind_the_av_its_way_in_its_corridor():
    def car(i, x, y, h=0.0, w=1.8):
        return Vehicle(f"c{i}", "av", x, y, 13.0 * math.cos(h), 13.0 * math.sin(h), h, 4.5, w)

    cars = [car(0, 680.0, -2.25),  # 20 m behind, same corridor: follows
            car(1, 680.0, -0.6),  # behind, 1.65 m to the left (< 1.8): its corridor overlaps
            car(2, 680.0, 0.0, w=1.6),  # behind, 2.25 m to the left: another corridor
            car(3, 720.0, -2.25),  # ahead
            car(4, 696.0, -2.25),  # 4 m behind: the two overlap along the road, not wholly behind
            car(5, 680.0, -2.25, math.pi),  # behind but facing the AV
            car(6, 680.0, -2.25, 0.6)]  # behind, 34° off the AV's heading
    obs = road_obs(cars)
    f = scene_mod.followers(np.asarray(obs.ego), others_array(obs), P)
    assert f.tolist() == [True, True, False, False, False, False, False]
    # a road's scene holds them where they are (the follower keeps the gap), the rest move; a lot's moves all
    def speeds(kind):
        sc = Scene.from_observation(road_obs(cars, kind=kind))
        return sorted(np.round(np.hypot(sc.others[:, 2], sc.others[:, 3]), 6).tolist())

    assert speeds("exit") == [0.0, 0.0] + [13.0] * 5 and speeds("spot") == [13.0] * 7


def test_followers_are_measured_along_their_own_path_not_the_avs_heading():
    """A car in the AV's lane 58 m behind while the AV points 4° off the road, and one 17 m behind an AV
    standing 39° askew in a queue: both paths run into the AV from behind, so both follow it. A car whose
    path passes 3 m beside the askew AV does not."""
    def car(i, x, y, vx):
        return Vehicle(f"c{i}", "human", x, y, vx, 0.0, 0.0, 4.5, 1.8)

    off = make_state(700.0, -2.25, math.radians(-4.0), 0.0)
    assert scene_mod.followers(off, others_array(road_obs([car(0, 642.0, -2.0, 14.0)])), P).tolist() == [True]
    askew = make_state(700.0, -2.25, math.radians(39.0), 0.0)
    cars = [car(1, 683.0, -3.0, 3.0), car(2, 683.0, -6.5, 3.0)]
    assert scene_mod.followers(askew, others_array(road_obs(cars)), P).tolist() == [True, False]


def test_road_collision_cost_is_the_expected_one():
    # Beside a human car at a constant separating gap c for 5 planning steps: on a road the collision term at
    # step τ is λ_collide · max_τ'≤τ Φ(-c / (g τ' dt)), the probability of overlap under the other's spread
    # (growth g), absorbing; the AV's own predicted std does not enter it. A parked car counts as it stands:
    # [c < 0]. In a lot the thresholded indicator [c < κσ + g τ dt].
    cfg = PreferenceConfig(exit_other_growth=0.5, other_growth=0.5)
    T, dt = 5, 0.2
    a = np.zeros((1, T, 2))
    s = np.broadcast_to(make_state(700.0, -2.25, 0.0, 0.0), (1, T, 5)).copy()

    def collide_part(kind, gap, sigma, who="human"):
        other = Vehicle("p", who, 700.0, -2.25 + P.width + gap, 0.0, 0.0, 0.0, P.length, P.width)
        sc = dataclasses.replace(Scene.from_observation(road_obs([other], kind=kind)), dt=dt)
        std = np.full((1, T), sigma)
        on = reward_mod.reward(s, a, np.zeros(2), sc, cfg, std)[0]
        return reward_mod.reward(s, a, np.zeros(2), sc, dataclasses.replace(cfg, collide=0.0), std)[0] - on

    tau = np.arange(1, T + 1)
    for gap in (0.3, 0.05, -0.2, 1.0):
        p_overlap = np.array([0.5 * (1.0 + math.erf(-gap / (0.5 * k * dt) / math.sqrt(2.0))) for k in tau])
        p_overlap = np.maximum.accumulate(p_overlap)  # absorbing: the largest so far
        for sigma in (0.0, 0.4):
            np.testing.assert_allclose(collide_part("exit", gap, sigma), cfg.collide * p_overlap, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(collide_part("exit", gap, sigma, "parked"), cfg.collide * (gap < 0), atol=1e-9)
        lot = cfg.collide * (gap < 0.15 + 0.5 * tau * dt)
        np.testing.assert_allclose(collide_part("spot", gap, 0.15), lot, atol=1e-9)


def test_a_shared_heading_gives_the_terms_bit_for_bit():
    # expected_free_energy computes cos h, sin h and the speed once (reward.Heading) for every term; each term
    # alone computes them itself: the two must agree exactly, in a lot (convex boundary) and on a road (walls)
    from controllers.preference import Heading
    from cosim.core.dynamics import speed

    rng = np.random.default_rng(7)
    others = [Vehicle("h0", "car", 712.0, -1.0, 11.0, 0.5, 0.05, 4.5, 1.8),
              Vehicle("p0", "parked", 690.0, -3.6, 0.0, 0.0, 0.0, 4.5, 1.8)]
    lot, road = scene(parked=("B0", "B2")), Scene.from_observation(road_obs(others))
    for sc, centre in ((lot, (10.5, 9.5)), (road, (700.0, -2.25))):
        states = np.zeros((17, 12, 5))
        states[..., 0] = centre[0] + rng.normal(0, 3, (17, 12))
        states[..., 1] = centre[1] + rng.normal(0, 1, (17, 12))
        states[..., 2:4] = rng.normal(0, 5, (17, 12, 2))
        states[..., 4] = rng.uniform(-4, 4, (17, 12))
        hd = Heading.of(states)
        assert np.array_equal(hd.speed, speed(states))
        assert np.array_equal(vehicle_clearance(states, sc), vehicle_clearance(states, sc, None, hd))
        assert np.array_equal(boundary_clearance(states, sc), boundary_clearance(states, sc, hd))
        for a, b in zip(goal_terms(states, sc, 3.0), goal_terms(states, sc, 3.0, hd), strict=True):
            assert np.array_equal(a, b)
        steer = rng.uniform(-0.7, 0.7, (17, 12))
        assert np.array_equal(propagate_variance(states, np.full(5, 0.01), 0.2, 2.7, steer),
                              propagate_variance(states, np.full(5, 0.01), 0.2, 2.7, steer, hd))


def test_curve_speed_keeps_the_lateral_acceleration_within_the_tyres_grip():
    # v² |κ| = a_lat: a 10 m radius at 5 m/s² allows sqrt(50) m/s; straight or gentle curves keep the cap
    assert reward_mod.curve_speed(0.1, 1.0, 5.0, 13.89) == pytest.approx(math.sqrt(50.0))
    assert reward_mod.curve_speed(-0.1, 1.0, 5.0, 13.89) == pytest.approx(math.sqrt(50.0))
    assert reward_mod.curve_speed(0.0, 1.0, 5.0, 13.89) == 13.89
    assert reward_mod.curve_speed(0.001, 1.0, 5.0, 13.89) == 13.89  # a 1 km radius
    assert reward_mod.lateral_accel(P) == P.max_accel


def test_exits_charge_the_speed_above_the_curves():
    # The same speed along a straight line and round a 10 m radius: on an exit only the turn costs
    # λ_over (v - sqrt(a_lat R))² per step; in a lot the curve's limit does not apply (its own does).
    cfg = PreferenceConfig()
    v, R, T, dt = 12.0, 10.0, 6, 0.2
    th = v * dt / R * np.arange(1, T + 1)
    turn = np.stack([make_state(R * math.sin(a), R * (1 - math.cos(a)), v, a) for a in th])[None]
    line = np.stack([make_state(v * dt * k, 0.0, v, 0.0) for k in range(1, T + 1)])[None]
    road = dataclasses.replace(scene(), spot=False, goal=np.array([200.0, 0.0, 0.0]), others=np.zeros((0, 7)),
                               mobile=np.zeros(0, dtype=bool))
    far = dataclasses.replace(cfg, progress=0.0, exit_lateral=0.0, heading=0.0, safety=0.0, collide=0.0)
    r_turn = reward_mod.reward(turn, np.zeros((1, T, 2)), np.zeros(2), road, far)
    r_line = reward_mod.reward(line, np.zeros((1, T, 2)), np.zeros(2), road, far)
    v_k = math.sqrt(P.max_accel * R)
    assert r_line == pytest.approx(np.zeros((1, T)), abs=1e-9)
    # κ is the heading change over the step's chord, a little shorter than its arc
    assert r_turn == pytest.approx(np.full((1, T), -cfg.overspeed * (v - v_k) ** 2), rel=1e-2)
    slow = np.stack([make_state(R * math.sin(a), R * (1 - math.cos(a)), v_k * 0.9, a) for a in th])[None]
    assert reward_mod.reward(slow, np.zeros((1, T, 2)), np.zeros(2), road, far) == pytest.approx(np.zeros((1, T)))


def _corner(turns):
    """A right turn: the exit at (3, 0) heading north, out of an approach x in [0, 6] into an arm y in [0, 6]
    to the east; ``turns``: the scene knows the way on turns (``Scene.way_turns``)."""
    right = np.array([(6.0, -30.0), (6.0, 0.0), (40.0, 0.0)])
    left = np.array([(40.0, 6.0), (0.0, 6.0), (0.0, -30.0)])
    ring = np.concatenate([right, left])
    sc = Scene(np.array([3.0, 0.0, math.pi / 2]), False, P, 0.2, np.zeros((0, 7)), ring, np.roll(ring, -1, 0),
               False)
    return dataclasses.replace(sc, walls=(left[:-1], left[1:], right[:-1], right[1:]), way_turns=turns)


def test_past_an_exit_whose_way_on_turns_progress_counts_along_the_walls():
    """Past the exit line of a right turn a rollout into the turn beats one straight on toward the outer wall
    (their progress along the road, without the exit's lateral and heading terms); in the exit's frame alone
    (the way on along its heading) the straight one wins. Before the line both agree."""
    turned = [make_state(3.0, -1.0, math.pi / 2, 0.0), make_state(4.5, 1.5, 0.8, 0.0), make_state(8.0, 3.0, 0.0, 0.0)]
    straight = [make_state(3.0, y, math.pi / 2, 0.0) for y in (-1.0, 1.5, 3.5)]
    s = np.array([turned, straight])
    a, prev = np.zeros((2, 3, 2)), np.zeros(2)
    cfg = dataclasses.replace(PreferenceConfig(), safety=0.0, collide=0.0, smooth=0.0)
    turning = reward_mod.reward(s, a, prev, _corner(True), cfg)
    along = reward_mod.reward(s, a, prev, _corner(False), cfg)
    assert turning[0, 2] > turning[1, 2]
    assert along[1, 2] > along[0, 2]
    np.testing.assert_array_equal(turning[:, 0], along[:, 0])
    assert turning[0, 2] == pytest.approx(cfg.progress * (1.5 + 3.5))


def test_the_way_on_turns_off_beyond_a_crossing_angle():
    assert scene_mod.turns_off((0.0, 0.0, math.pi / 2), (40.0, 3.0, 0.0))
    assert scene_mod.turns_off((0.0, 0.0, 0.0), (40.0, 3.0, -0.6))
    assert not scene_mod.turns_off((0.0, 0.0, 0.0), (100.0, 10.0, 0.2))
    assert not scene_mod.turns_off((0.0, 0.0, math.pi), (-100.0, 0.0, -math.pi))
