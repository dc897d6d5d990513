"""EFE terms and the preference on hand-computable cases."""

import math

import numpy as np
import pytest

from controllers.efe import EFEConfig, ambiguity, expected_free_energy, policy_posterior, propagate_variance, risk
from controllers.reward import (
    PreferenceConfig,
    Scene,
    boundary_clearance,
    boundary_edges,
    goal_terms,
    in_spot,
    vehicle_clearance,
)
from controllers.testing import make_observation, parked_cars
from cosim.dynamics import VehicleParams, make_state, rollout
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
