"""AIF on an unmarked road (issue 5, item 3): the lot-trained controller drives through segments.

A real `cosim run` of `unmarked-road` (libsumo, zenoh, the controller process, human traffic), shortened
with `--steps`; and the road-lot geometry the exit preference relies on (open ends, side walls).
"""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from shapely.geometry import Polygon
from shapely.ops import unary_union

import networks
from controllers.preference import boundary_edges, road_walls
from controllers.preference.geometry import chain_nearest as _chain_nearest
from cosim.core.bus import SCHEMA_VERSION, Observation, Vehicle, VehicleSpec
from cosim.core.dynamics import VehicleParams, make_state, step, wrap_angle
from networks.geometry import vehicle_polygon


@pytest.mark.parametrize("name", ["unmarked-road", "unmarked-curve", "unmarked-bottleneck", "unmarked-two-way"])
@pytest.mark.parametrize("joined", [False, True])
def test_road_walls_leave_both_ends_open(name, joined):
    """For every segment, alone or joined with the next, the walls are the two sides: the entry, the exit and
    the far end are open (the centre of each end is well inside both walls)."""
    segs = networks.get(name).segments
    for i, seg in enumerate(segs):
        nxt = segs[i + 1] if joined and i + 1 < len(segs) else None
        poly = unary_union([seg.polygon, nxt.polygon]) if nxt else seg.polygon
        a, b, _ = boundary_edges(np.asarray(poly.exterior.coords[:-1]))
        e = seg.exit_pose
        walls = road_walls(a, b, np.array([e.x, e.y, e.h]))
        assert walls is not None, (name, i)
        # the ends as an observation carries them find the same walls
        ends = np.array([[p.x, p.y, p.h] for p in (seg.entry, (nxt or seg).exit_pose)])
        assert all(np.array_equal(u, v) for u, v in zip(walls, road_walls(a, b, np.zeros(3), ends), strict=True))
        for p in (seg.entry, e, (nxt or seg).exit_pose):
            for ca, cb in (walls[:2], walls[2:]):
                d = _chain_nearest(np.array([p.x]), np.array([p.y]), ca, cb)[2][0]
                assert d > 1.0, (name, i, joined, p, d)


# a left turn whose right wall runs round two other approaches' mouths (72 m) and whose left wall is the
# inner corner (20 m): entered from the south at y = -10 (the entry edge in two collinear pieces), left to
# the west at x = -10
UNEQUAL = [(0.0, -10.0), (3.5, -10.0), (6.0, -10.0), (6.0, -6.0), (16.0, -6.0), (16.0, 6.0), (6.0, 6.0),
           (6.0, 16.0), (-6.0, 16.0), (-6.0, 6.0), (-10.0, 6.0), (-10.0, 0.0), (0.0, 0.0)]


@pytest.mark.parametrize("joined", [False, True])
def test_road_walls_of_very_unequal_walls_end_at_the_entry_and_exit(joined):
    """The ends are the edges on the lines across the entry's and the far end's poses, however long each
    wall is: the inner corner is the left wall, the way round the mouths the right one."""
    verts = list(UNEQUAL)
    far = np.array([-10.0, 3.0, math.pi])
    if joined:  # the next segment west of the exit: the exit is inside, the far end 30 m on
        verts[10:12] = [(-40.0, 6.0), (-40.0, 0.0)]
        far = np.array([-40.0, 3.0, math.pi])
    a, b, _ = boundary_edges(np.array(verts))
    ends = np.array([[3.0, -10.0, math.pi / 2], far])
    la, lb, ra, rb = road_walls(a, b, np.array([-10.0, 3.0, math.pi]), ends)
    assert la.tolist() == [list(verts[11]), [0.0, 0.0]] and lb[-1].tolist() == [0.0, -10.0]
    assert ra[0].tolist() == [6.0, -10.0] and rb[-1].tolist() == list(verts[10])
    assert len(ra) == 8  # every edge round the mouths, none of the entry's two pieces


def test_road_walls_without_ends_found_guess_them_from_the_goal():
    """Ends whose lines no edge lies on (an observation of another place) leave the guess from the goal."""
    a, b, _ = boundary_edges(np.array([(0.0, 0.0), (40.0, 0.0), (40.0, 6.0), (0.0, 6.0)]))
    goal = np.array([40.0, 3.0, 0.0])
    guessed = road_walls(a, b, goal)
    assert guessed is not None and len(guessed[0]) == len(guessed[2]) == 1
    stray = np.array([[5.0, 3.0, 0.0], [35.0, 3.0, 0.0]])
    assert all(np.array_equal(u, v) for u, v in zip(guessed, road_walls(a, b, goal, stray), strict=True))


@pytest.mark.slow
def test_aif_drives_through_road_segments(tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "cosim", "run", "unmarked-road", "--controller", "aif", "--seed", "1",
                        "--steps", "400", "--out", str(out), "--deadline-ms", "1000"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["segments_completed"] >= 4, s
    assert s["collisions"] == 0 and s["sumo_collisions"] == 0 and s["fallback_steps"] == 0, s
    assert s["av_speed_mps"] > 8.0, s


def test_aif_evades_an_oncoming_car_that_stops_in_its_path():
    """A scene of unmarked-two-way (1200 veh/h, 3 AVs) as a closed loop without SUMO: on the AV's half of
    the carriageway an oncoming car 0.6 m into its path brakes to a stop; another AV follows 20 m behind.
    Without the expected collision cost and the follower rule every candidate scores as a collision; with
    them the AV moves over, slows and passes."""
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    from controllers.aif import AIFController
    from controllers.predictor import load_predictor

    p, dt = VehicleParams(), 0.1
    spec = VehicleSpec(p.length, p.width, p.wheelbase, p.max_accel, p.max_steer, p.max_speed, p.max_reverse_speed)
    boundary = ((700.0, 0.0), (800.0, 0.0), (800.0, -4.5), (700.0, -4.5), (600.0, -4.5), (600.0, 0.0))
    lot = Polygon(boundary)
    ctrl = AIFController(0, load_predictor(None))
    ego = make_state(690.0, -2.25, 13.89, 0.0)
    car = [760.0, -1.04, -16.0]  # x, y, vx
    fol = [670.0, 13.89]  # x, speed
    gaps, speeds = [], []
    for k in range(60):
        others = (Vehicle("car", "human", car[0], car[1], car[2], 0.0, math.pi, 4.5, 1.8),
                  Vehicle("av1", "av", fol[0], -2.25, fol[1], 0.0, 0.0, 4.5, 1.8))
        obs = Observation(SCHEMA_VERSION, "t", k, k * dt, dt, "av2", tuple(map(float, ego)), (800.0, -2.25, 0.0),
                          "exit", boundary, others, spec)
        if k == 0:
            ctrl.reset(obs)
        a = ctrl.act(obs)
        ego = step(ego, np.array([a.throttle, a.steer]), p, dt)
        ego[4] = wrap_angle(ego[4])
        car[0] += car[2] * dt
        car[2] = min(0.0, car[2] + 4.0 * dt)  # 4 m/s² to a stop
        fol[1] = max(0.0, min(13.89, math.hypot(ego[2], ego[3]) + (ego[0] - fol[0] - 12.0) / 2.0))  # keeps 12 m
        fol[0] += fol[1] * dt
        poly = vehicle_polygon(ego[0], ego[1], ego[4], p.length, p.width)
        assert lot.contains(poly), (k, ego)
        gaps.append(poly.distance(vehicle_polygon(car[0], car[1], math.pi, 4.5, 1.8)))
        speeds.append(math.hypot(ego[2], ego[3]))
    assert min(gaps) > 0.05, min(gaps)
    assert ego[0] > car[0] + 5.0  # passed it
    assert min(speeds) < 10.0  # and slowed for it
