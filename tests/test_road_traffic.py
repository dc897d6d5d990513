"""Road traffic in the AIF's preference: others predicted along the road, a passing gap by relative speed.

Unit tests of :meth:`Scene.other_poses` on a road, :func:`passing_gaps`, :func:`other_velocities` and the
reward's kept gap (pure logic); and a closed loop without SUMO: an oncoming car and a bicycle that drift
3° toward the centre line of a two-way road do not make the AV reverse into the car behind it.
"""

import dataclasses
import math

import numpy as np
import pytest
from shapely.geometry import Polygon

from controllers.preference import PreferenceConfig, Scene
from controllers.preference.objective import other_velocities, passing_gaps, reward
from controllers.preference.scene import LANE_FOLLOW_TIME
from cosim.core.bus import SCHEMA_VERSION, Observation, Vehicle, VehicleSpec
from cosim.core.dynamics import VehicleParams, make_state, step, wrap_angle
from networks.geometry import vehicle_polygon

HALF = ((700.0, 0.0), (800.0, 0.0), (800.0, -2.4), (700.0, -2.4), (600.0, -2.4), (600.0, 0.0))
"""The AV's half of a two-way road, 2.4 m wide along +x; the oncoming half is ``y > 0``."""
P = VehicleParams()
SPEC = VehicleSpec(P.length, P.width, P.wheelbase, P.max_accel, P.max_steer, P.max_speed, P.max_reverse_speed)


def _obs(ego, others, k=0, goal_kind="exit", boundary=HALF):
    goal = (800.0, -1.2, 0.0)
    return Observation(SCHEMA_VERSION, "t", k, k * 0.1, 0.1, "av0", tuple(map(float, ego)), goal, goal_kind,
                       boundary, tuple(others), SPEC)


def _oncoming(x, y, speed, angle, length=4.5, width=1.8, name="car"):
    """A westbound vehicle heading ``angle`` [rad] toward the centre line (−y)."""
    h = -math.pi + angle
    return Vehicle(name, "human", x, y, speed * math.cos(h), speed * math.sin(h), h, length, width)


def test_road_traffic_turns_to_the_road_instead_of_drifting_across_it():
    """3° toward the centre line at 13.9 m/s: held 4 s that is 2.9 m aside; along the road at most
    ``v sin 3° · LANE_FOLLOW_TIME``, the heading ending along the road, the speed kept."""
    ego = make_state(650.0, -1.2, 13.89, 0.0)
    angle, v = math.radians(3.0), 13.89
    sc = Scene.from_observation(_obs(ego, [_oncoming(760.0, 1.2, v, angle)]), dt=0.2)
    assert sc.walls is not None
    x, y, h = sc.other_poses(20)
    bound = v * math.sin(angle) * LANE_FOLLOW_TIME
    assert 0.9 * bound < 1.2 - y[-1, 0] <= bound + 1e-9
    assert abs(wrap_angle(h[-1, 0] - math.pi)) < math.radians(0.2)
    steps = np.hypot(np.diff(x[:, 0]), np.diff(y[:, 0]))
    assert np.allclose(steps, v * 0.2, rtol=1e-6)
    xs, ys, _ = dataclasses.replace(sc, walls=None).other_poses(20)  # no road: constant velocity
    assert 1.2 - ys[-1, 0] == pytest.approx(v * math.sin(angle) * 4.0)
    assert x[-1, 0] < xs[-1, 0]  # further west: its way turns along the road, the held one stays oblique


def test_road_traffic_that_stands_stays_where_it_is():
    ego = make_state(650.0, -1.2, 13.89, 0.0)
    parked = Vehicle("p", "human", 700.0, 0.9, 0.0, 0.0, math.pi - 0.2, 4.5, 1.8)
    x, y, h = Scene.from_observation(_obs(ego, [parked]), dt=0.2).other_poses(10)
    assert np.all(x == 700.0) and np.all(y == 0.9) and np.all(h == math.pi - 0.2)


def test_other_velocities_are_the_poses_differences():
    now = np.array([[0.0, 0.0], [5.0, 1.0]])
    t = np.arange(1, 4)[:, None] * 0.2
    vel = other_velocities(now, now[:, 0] + t * np.array([3.0, 0.0]), now[:, 1] + t * np.array([-1.0, 0.0]), 0.2)
    assert vel.shape == (3, 2, 2)
    assert np.allclose(vel[..., 0], [3.0, 0.0]) and np.allclose(vel[..., 1], [-1.0, 0.0])


def test_the_passing_gap_counts_for_vehicles_on_the_avs_road_only():
    """On the AV's half (a car stopping in its path) the gap time; in the other half, and in a lot, none."""
    ego = make_state(650.0, -1.2, 13.89, 0.0)
    inside, other_half = _oncoming(700.0, -0.5, 0.0, 0.0), _oncoming(720.0, 0.9, 13.89, 0.0, name="c2")
    sc = Scene.from_observation(_obs(ego, [inside, other_half]))
    gaps = passing_gaps(sc, np.ones(2, dtype=bool), 0.02)
    by_x = dict(zip(sc.others[:, 0].tolist(), gaps.tolist(), strict=True))
    assert by_x == {700.0: 0.02, 720.0: 0.0}
    lot = Scene.from_observation(_obs(ego, [inside, other_half], goal_kind="spot"))
    assert not passing_gaps(lot, np.ones(2, dtype=bool), 0.02).any()


def test_the_kept_gap_grows_with_the_relative_speed():
    """Beside a stopped car 0.3 m away on its road, the cost of the kept gap is larger at 13.9 m/s than at
    5 m/s; beside a car as close in the other half there is none."""
    cfg = PreferenceConfig()
    off = dataclasses.replace(cfg, pass_gap_time=0.0)
    wide = ((700.0, 0.0), (800.0, 0.0), (800.0, -4.5), (700.0, -4.5), (600.0, -4.5), (600.0, 0.0))

    def cost(car, v, y_ego, boundary):
        sc = Scene.from_observation(_obs(make_state(690.0, y_ego, v, 0.0), [car], boundary=boundary), dt=0.2)
        s = np.array([[[700.0, y_ego, v, 0.0, 0.0]]])  # alongside the car, one planning step ahead
        a = np.zeros((1, 1, 2))
        return float(reward(s, a, np.zeros(2), sc, off)[0, 0] - reward(s, a, np.zeros(2), sc, cfg)[0, 0])

    in_path = Vehicle("s", "human", 700.0, -1.1, 0.0, 0.0, math.pi, 4.5, 1.8)  # 0.3 m left of an AV at -3.2
    slow, fast = cost(in_path, 5.0, -3.2, wide), cost(in_path, 13.89, -3.2, wide)
    assert 0.0 < slow < fast
    other_half = Vehicle("s", "human", 700.0, 0.9, 0.0, 0.0, math.pi, 4.5, 1.8)  # 0.3 m left of an AV at -1.2
    assert cost(other_half, 13.89, -1.2, HALF) == 0.0


def test_aif_does_not_reverse_for_oncoming_traffic_drifting_to_the_centre_line():
    """A seed-13-like scene of user-narrow without SUMO: on a two-way road 2.4 m per direction an oncoming
    car and a bicycle drift 3° toward the centre line until their edges are on it, a car follows the AV
    12 m behind. Extrapolated at constant velocity they cross into the AV's half within the horizon and
    reversing looks cheaper; predicted along the road, the AV goes on and passes them."""
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    from controllers.aif import AIFController
    from controllers.predictor import load_predictor

    dt, angle = 0.1, math.radians(3.0)
    ctrl = AIFController(0, load_predictor(None))
    ego = make_state(650.0, -1.2, 13.89, 0.0)
    onc = [[760.0, 1.8, 13.89, 4.5, 1.8], [730.0, 2.0, 5.5, 1.8, 0.65]]  # x, y, speed, length, width
    fol = [630.0, 13.89]  # x, speed
    lot = Polygon(HALF)
    speeds, gaps = [], []
    for k in range(80):
        hs = [-math.pi + (angle if o[1] > o[4] / 2 + 1e-9 else 0.0) for o in onc]
        others = [Vehicle(f"o{i}", "human", o[0], o[1], o[2] * math.cos(h), o[2] * math.sin(h), h, o[3], o[4])
                  for i, (o, h) in enumerate(zip(onc, hs, strict=True))]
        others.append(Vehicle("fol", "human", fol[0], -1.2, fol[1], 0.0, 0.0, 4.5, 1.8))
        obs = _obs(ego, others, k)
        if k == 0:
            ctrl.reset(obs)
        a = ctrl.act(obs)
        ego = step(ego, np.array([a.throttle, a.steer]), P, dt)
        ego[4] = wrap_angle(ego[4])
        for o, h in zip(onc, hs, strict=True):
            o[0] += o[2] * math.cos(h) * dt
            o[1] = max(o[4] / 2, o[1] + o[2] * math.sin(h) * dt)  # rides with its edge on the line
        fol[1] = max(0.0, min(13.89, math.hypot(ego[2], ego[3]) + (ego[0] - fol[0] - 12.0) / 2.0))
        fol[0] += fol[1] * dt
        poly = vehicle_polygon(ego[0], ego[1], ego[4], P.length, P.width)
        assert lot.contains(poly), (k, ego)
        gaps.append(min(poly.distance(vehicle_polygon(o[0], o[1], h, o[3], o[4]))
                        for o, h in zip(onc, hs, strict=True)))
        speeds.append(ego[2] * math.cos(ego[4]) + ego[3] * math.sin(ego[4]))
    assert min(speeds) > -0.1, min(speeds)  # never backs toward the car behind
    assert min(gaps) > 0.05, min(gaps)
    assert ego[0] > max(o[0] for o in onc) + 5.0  # passed both


def test_a_vehicle_crossing_the_road_keeps_its_velocity():
    """More than 45° off the road's direction (a junction's side approach) it is not drawn along the road."""
    ego = make_state(650.0, -1.2, 13.89, 0.0)
    crossing = Vehicle("x", "human", 700.0, 5.0, 0.0, -8.0, -math.pi / 2, 4.5, 1.8)
    sc = Scene.from_observation(_obs(ego, [crossing]), dt=0.2)
    x, y, h = sc.other_poses(10)
    assert np.allclose(x[:, 0], 700.0) and np.allclose(y[:, 0], 5.0 - 8.0 * 0.2 * np.arange(1, 11))
    assert np.all(h[:, 0] == -math.pi / 2)
