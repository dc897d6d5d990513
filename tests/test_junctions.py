"""Junction metrics (wait, PET, humans' time through) and the AV through a crossroads with crossing traffic."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from shapely.geometry import box

from cosim import sumo
from cosim.core import dynamics
from cosim.run.junction import PET_CELL, JunctionMetrics, movement
from cosim.run.vehicles import AV
from cosim.sumo import World
from networks.geometry import Pose, Segment
from networks.vtypes import AV_PARAMS

DT = 0.1
H_LEN, H_WID = 4.0, 1.8
"""The synthetic human's footprint [m]."""


def _junction() -> Segment:
    """A 20 m square junction segment (index 1) at the origin, entered from the south."""
    return Segment("s1", 1, box(-10, -10, 10, 10), Pose(0, -10, math.pi / 2), Pose(0, 10, math.pi / 2), 6.0,
                   kind="junction", extra={"junction": "C"})  # fmt: skip


def _world(hx: float, hy: float, h: float, v: float) -> World:
    row = np.zeros((1, len(sumo.COLUMNS)))
    row[0, [sumo.X, sumo.Y, sumo.H, sumo.SPEED, sumo.LENGTH, sumo.WIDTH]] = hx, hy, h, v, H_LEN, H_WID
    row[0, sumo.VX], row[0, sumo.VY] = v * math.cos(h), v * math.sin(h)
    return World(("h0",), ("car",), row)


def _drive(av_y, human_x, steps):
    """AV north along x = 0 at ``av_y(t)``; a human east along y = 0 at ``human_x(t)``: the metrics after."""
    av = AV.at("av0", "exit", np.array(dynamics.make_state(0.0, av_y(0.0), 0.0, math.pi / 2)), AV_PARAMS)
    m = JunctionMetrics({"av0": [_junction()]})
    for k in range(steps + 1):
        t = k * DT
        y = av_y(t)
        v = (av_y(t + DT) - y) / DT
        av.plant.state = np.array(dynamics.make_state(0.0, y, v, math.pi / 2))
        av.segment = 0 if y < -10 else 1 if y <= 10 else 2
        m.check(t, DT, _world(human_x(t), 0.0, 0.0, 10.0), ["human"], [av])
    return m


def _pet_continuous(av_y0, v_av, hx0, v_h):
    """PET of the conflict cells' corner: the human's rear leaves the cell, then the AV's front reaches it."""
    # conflict cells: centres inside both paths (|x| <= AV half width, |y| <= human half width)
    centres = np.arange(-10 + PET_CELL / 2, 10, PET_CELL)
    xs = centres[np.abs(centres) <= AV_PARAMS.width / 2]
    ys = centres[np.abs(centres) <= H_WID / 2]
    t_h_last = (xs.max() + H_LEN / 2 - hx0) / v_h
    t_av_first = (ys.min() - AV_PARAMS.length / 2 - av_y0) / v_av
    return t_av_first - t_h_last


def test_pet_human_first_then_av():
    m = _drive(lambda t: -15.0 + 5.0 * t, lambda t: -20.0 + 10.0 * t, 80)
    (entry,) = m.av_entries("av0", DT)
    expected = _pet_continuous(-15.0, 5.0, -20.0, 10.0)
    assert expected > 0
    assert abs(entry["min_pet_s"] - expected) <= DT + 1e-9
    assert entry["pet_with"] == "h0"
    assert entry["waited_s"] == 0.0
    # the AV's centre is inside the 20 m square for 20 m at 5 m/s: 4 s (first to last step, plus one)
    assert abs(entry["time_through_s"] - 4.0) <= DT + 1e-9
    assert entry["movement"] == "N-straight"


def test_pet_av_first_then_human():
    # the AV crosses y = 0 at t = 1 s; the human reaches x = 0 at t = 3 s
    m = _drive(lambda t: -5.0 + 5.0 * t, lambda t: -30.0 + 10.0 * t, 60)
    (entry,) = m.av_entries("av0", DT)
    # the AV's rear (centre - 2.25) leaves the top conflict cell (y = 0.75), then the human's front
    # (centre + 2) reaches the AV's leftmost conflict cell (x = -0.75)
    t_av_last = (0.75 + AV_PARAMS.length / 2 + 5.0) / 5.0
    t_h_first = (-0.75 - H_LEN / 2 + 30.0) / 10.0
    assert abs(entry["min_pet_s"] - (t_h_first - t_av_last)) <= DT + 1e-9


def test_pet_zero_on_overlap_and_none_without_conflict():
    # both reach the centre at t = 2 s: their footprints overlap there
    m = _drive(lambda t: -10.0 + 5.0 * t, lambda t: -20.0 + 10.0 * t, 60)
    assert m.av_entries("av0", DT)[0]["min_pet_s"] == 0.0
    # the human never comes near the AV's path
    m = _drive(lambda t: -15.0 + 5.0 * t, lambda t: -60.0, 60)
    assert m.av_entries("av0", DT)[0]["min_pet_s"] is None


def test_wait_counts_only_near_the_junction():
    # stopped 2 s 1 m before the polygon (inside APPROACH), then across at 5 m/s
    def y_near(t):
        return -11.0 if t < 2.0 else -11.0 + 5.0 * (t - 2.0)

    m = _drive(y_near, lambda t: -60.0, 80)
    assert abs(m.av_entries("av0", DT)[0]["waited_s"] - 2.0) <= DT + 1e-9

    # stopped 2 s 40 m before it: not waiting at the junction
    def y_far(t):
        return -50.0 if t < 2.0 else -50.0 + 5.0 * (t - 2.0)

    m = _drive(y_far, lambda t: -60.0, 200)
    assert m.av_entries("av0", DT)[0]["waited_s"] == 0.0


def test_humans_time_through_by_movement():
    m = JunctionMetrics({"av0": [_junction()]})
    for k in range(60):  # east at 10 m/s from x = -15: inside for x in [-10, 10], 2 s
        m.check(k * DT, DT, _world(-15.0 + 10.0 * k * DT, -3.0, 0.0, 10.0), ["human"], [])
    (tot,) = m.totals(DT)
    assert tot["humans_through"] == 1
    assert abs(tot["human_time_median_s"] - 2.0) <= DT + 1e-9
    assert list(tot["human_time_by_movement_s"]) == ["E-straight"]


def test_movement_names():
    assert movement(math.pi / 2, math.pi) == "N-left"
    assert movement(math.pi / 2, 0.0) == "N-right"
    assert movement(0.0, 0.1) == "E-straight"
    assert movement(-math.pi / 2, math.pi / 2) == "S-back"


@pytest.mark.parametrize("table", [
    {"kind": "crossroads", "turn": "left"}, {"kind": "crossroads", "turn": "straight"},
    {"kind": "crossroads", "turn": "right"}, {"kind": "t-junction", "turn": "left"},
    {"kind": "t-junction", "turn": "right"}, {"kind": "roundabout"}, {"kind": "merge"},
], ids=lambda t: "-".join(map(str, t.values())))
def test_walls_of_junction_scenes_end_at_the_entry_and_exit(table):
    """Each segment's lot as the AV observes it (netconvert's network, :class:`Area`'s boundary and ends):
    every edge outside the two walls lies on the entry's or the far end's line, and the middle of each end
    is at least the narrowest road's half width from both walls (open)."""
    import networks
    from controllers.preference import boundary_edges, road_walls
    from controllers.preference.geometry import ON_LINE, chain_nearest
    from cosim.run.area import Area

    net = networks.resolve(table, "x.toml")
    area = Area(net)
    assert any(s.kind == "junction" for s in net.segments)
    half = min(s.exit_width for s in net.segments) / 2  # the narrowest end's
    for i, seg in enumerate(net.segments):
        a, b, _ = boundary_edges(np.asarray(area.boundary_tuple(i)))
        ends = np.array(area.ends(i))
        assert np.allclose(ends[0], [seg.entry.x, seg.entry.y, seg.entry.h])
        walls = road_walls(a, b, np.array([seg.exit_pose.x, seg.exit_pose.y, seg.exit_pose.h]), ends)
        assert walls is not None, i
        in_walls = {tuple(p) for p in np.vstack([walls[0], walls[2]])}
        rest = [k for k in range(len(a)) if tuple(a[k]) not in in_walls]
        assert rest, i
        for k in rest:
            off = [max(abs((q[0] - x) * math.cos(h) + (q[1] - y) * math.sin(h)) for q in (a[k], b[k]))
                   for x, y, h in ends]  # fmt: skip
            assert min(off) <= ON_LINE, (i, seg.kind, a[k], b[k])
        for x, y, _ in ends:
            for wa, wb in (walls[:2], walls[2:]):
                assert chain_nearest(np.array([x]), np.array([y]), wa, wb)[2][0] > half - 0.1, (i, seg.kind)


@pytest.mark.parametrize("table", [{"kind": "crossroads", "turn": "right"}, {"kind": "roundabout"}],
                         ids=lambda t: "-".join(map(str, t.values())))
def test_a_junction_is_never_the_far_end_of_a_lot(table):
    """The lot of a segment whose next is a junction runs on through it to the edge after it: its far end
    is that edge's exit, and the lot holds that edge's polygon; other segments see themselves and the next."""
    from shapely.geometry import Polygon

    import networks
    from cosim.run.area import Area

    net = networks.resolve(table, "x.toml")
    area = Area(net)
    segs = net.segments
    before = [i for i in range(len(segs) - 2) if segs[i + 1].kind == "junction"]
    assert before
    for i in range(len(segs) - 1):
        far = segs[i + 2] if i in before else segs[i + 1]
        assert np.allclose(area.ends(i)[1], [far.exit_pose.x, far.exit_pose.y, far.exit_pose.h]), i
        lot = Polygon(area.boundary_tuple(i))
        assert lot.buffer(1e-6).contains(far.polygon.buffer(-0.05)), i


def test_junction_ahead_is_the_way_from_the_exit_to_the_next_junction():
    """``Area.junction_ahead``: 0 on a junction and just before it, the chords of the segments in between
    before that, -1 past the last junction and on a corridor."""
    import networks
    from cosim.run.area import Area

    net = networks.resolve({"kind": "crossroads", "turn": "left"}, "x.toml")
    area, segs = Area(net), net.segments
    j = next(i for i, s in enumerate(segs) if s.kind == "junction")
    assert j >= 2 and area.junction_ahead(j) == 0.0 and area.junction_ahead(j - 1) == 0.0
    chord = math.hypot(segs[j - 1].exit_pose.x - segs[j - 1].entry.x, segs[j - 1].exit_pose.y - segs[j - 1].entry.y)
    assert area.junction_ahead(j - 2) == pytest.approx(chord)
    assert all(area.junction_ahead(i) == -1.0 for i in range(j + 1, len(segs)))
    road = Area(networks.get("unmarked-road"))
    assert {road.junction_ahead(i) for i in range(len(networks.get("unmarked-road").segments))} == {-1.0}


def _run(tmp_path, scenario, controller, *extra):
    out = tmp_path / f"run-{controller}"
    r = subprocess.run([sys.executable, "-m", "cosim", "run", str(scenario), "--controller", controller,
                        "--out", str(out), *extra], capture_output=True, text=True, timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stderr
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines() if x.strip()]
    return json.loads((out / "summary.json").read_text()), events, out


@pytest.mark.slow
def test_segment_completed_names_the_kind(tmp_path):
    import networks
    from cosim.scenario import load

    s, events, _ = _run(tmp_path, "unmarked-t-junction", "sumo", "--seed", "2")
    scen = load("unmarked-t-junction")
    net = networks.resolve(scen.network, scen.source)
    done = [e for e in events if e["event"] == "segment_completed"]
    assert done and {e["kind"] for e in done} == {"edge", "junction"}
    assert all(e["kind"] == net.segments[e["segment"]].kind for e in done)
    assert s["segments_total"] == len(net.segments) and s["segments_completed"] == len(done)
    (j,) = s["avs"][0]["junctions"]
    assert j["segment"] == next(g.index for g in net.segments if g.kind == "junction")
    assert j["time_through_s"] > 0


CROSSING_STREAM = """
name = "crossing-stream"
description = "crossroads; the AV straight from the south, a stream of cars crossing from the west on the main road"
seed = 1
step_length = 0.1
steps = 400

[network]
kind = "crossroads"
turn = "straight"
junction = "priority"

[[av]]
id = "av0"
goal = "exit"

[[flow]]
type = "car"
route = "W-E"
vehs_per_hour = 2400
begin = 0.0
end = 8.0
"""


@pytest.mark.slow
def test_aif_waits_for_crossing_cars(tmp_path):
    """Cars about 1.5 s apart cross the AV's way when it arrives: it gives way short of their lane, lets the
    first pass and crosses in a gap, one that keeps the gate's time gap to the cars either side."""
    import csv

    from controllers.aif.junction import SAFETY_GAP

    scen = tmp_path / "crossing.toml"
    scen.write_text(CROSSING_STREAM)
    s, events, out = _run(tmp_path, scen, "aif", "--deadline-ms", "3000")
    av = s["avs"][0]
    assert av["reached"] and s["collisions"] == 0 and s["sumo_collisions"] == 0
    rows = list(csv.DictReader((out / "trajectories.csv").open()))
    # the eastbound lane is y in [-6, 0]: the AV's front is short of it while its centre is below -6 - 2.25
    front_short = -6.0 - AV_PARAMS.length / 2
    av_rows = [(int(r["step"]), float(r["y"]), float(r["speed"])) for r in rows if r["id"] == "av0"]
    before = [v for _, y, v in av_rows if -40.0 < y < front_short]
    assert min(before) < 0.25 * 13.89  # it slowed for them before the conflict area
    enter = min(k for k, y, _ in av_rows if y > front_short)
    crossed_first = {r["id"] for r in rows if r["id"] != "av0" and int(r["step"]) < enter and abs(float(r["x"])) < 1}
    assert crossed_first  # at least one crossing car went through the conflict while the AV waited
    (j,) = av["junctions"]
    assert j["min_pet_s"] >= SAFETY_GAP  # (its stop may lie farther back than waited_s's window of two AV lengths)
    assert any(e["event"] == "controller_event" and e["detail"].get("kind") == "give_way" for e in events)


@pytest.mark.slow
def test_all_steps_runs_the_full_length_with_the_av_gone(tmp_path):
    """``--all-steps``: the run goes on after the AV's exit, without it; a plain run stops there."""
    s, events, out = _run(tmp_path, "unmarked-crossroads", "sumo", "--steps", "600", "--all-steps")
    (reached,) = [e for e in events if e["event"] == "goal_reached"]
    assert s["avs"][0]["reached"] and reached["step"] < 500 and s["steps"] == 600
    av_steps = [int(r.split(",")[0]) for r in (out / "trajectories.csv").read_text().splitlines()[1:]
                if r.split(",")[2] == "av0"]  # fmt: skip
    assert max(av_steps) <= reached["step"] + 1
    assert json.loads((out / "config.json").read_text())["all_steps"] is True
    short, _, _ = _run(tmp_path / "short", "unmarked-crossroads", "sumo", "--steps", "600")
    assert short["steps"] == reached["step"] or abs(short["steps"] - reached["step"]) <= 1


EMPTY_RIGHT_TURN = """
name = "empty-right-turn"
description = "crossroads without traffic; the AV from the south turns right"
seed = 1
step_length = 0.1
steps = 300

[network]
kind = "crossroads"
turn = "right"
junction = "priority"

[[av]]
id = "av0"
goal = "exit"
"""


@pytest.mark.slow
def test_an_av_that_gives_way_to_nobody_keeps_the_speed_of_its_turn(tmp_path):
    """Nothing to give way to: from cruise speed the AV slows no further than half the speed at which its
    turn (a quarter circle through the junction's entry and exit poses) takes the lateral acceleration the
    curve's limit allows (``lateral_accel``), and it reaches its exit. The lot ending at the junction's
    exit, or progress measured along the entry's heading past it, has it roll in at 1-3 m/s."""
    import csv

    import networks
    from controllers.preference.objective import lateral_accel
    from cosim.scenario import load

    scen = tmp_path / "right.toml"
    scen.write_text(EMPTY_RIGHT_TURN)
    s, events, out = _run(tmp_path, scen, "aif", "--deadline-ms", "3000", "--no-plot")
    assert s["avs"][0]["reached"] and s["collisions"] == 0
    net = networks.resolve(load(str(scen)).network, str(scen))
    (junction,) = [g for g in net.segments if g.kind == "junction"]
    radius = math.hypot(junction.exit_pose.x - junction.entry.x, junction.exit_pose.y - junction.entry.y) / 2**0.5
    v_turn = math.sqrt(lateral_accel(AV_PARAMS) * radius)
    done = {e["segment"]: e["step"] for e in events if e["event"] == "segment_completed"}
    rows = [r for r in csv.DictReader((out / "trajectories.csv").open()) if r["id"] == "av0"]
    speeds = [float(r["speed"]) for r in rows if int(r["step"]) <= done[junction.index]]
    cruising = next(i for i, v in enumerate(speeds) if v > 13.0)
    assert min(speeds[cruising:]) >= v_turn / 2, (min(speeds[cruising:]), v_turn)
