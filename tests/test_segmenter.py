"""networks.segmenter and the road/lot frames of cosim.core.frames: pure, no SUMO."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, Point

import networks
from cosim.core import frames
from networks.road import reference_line, road_network
from networks.segmenter import lot_view, segment_road

ARC = reference_line([(30.0, 0.0), (60.0, 1 / 50), (40.0, -1 / 40), (30.0, 0.0)], start=(5.0, -3.0, 0.4))
coords = st.floats(-1e3, 1e3, allow_nan=False)
headings = st.floats(-math.pi, math.pi, allow_nan=False)


def angle_diff(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


# --- frames ---------------------------------------------------------------------------------------------


@given(st.floats(-50, 250), st.floats(-20, 20), headings)
def test_road_frame_round_trip_on_a_straight_line(s, d, dh):
    line = [(10.0, 5.0), (110.0, 105.0), (210.0, 205.0)]  # collinear pieces: one straight line
    x, y, h = frames.road_to_enu(line, s, d, dh)
    s2, d2, dh2 = frames.enu_to_road(line, x, y, h)
    assert (s2, d2) == pytest.approx((s, d), abs=1e-6)
    assert angle_diff(dh2, dh) < 1e-9


@settings(max_examples=200)
@given(st.floats(0, 159.9), st.floats(-10, 10), headings)
@example(30.0, -1.0, 0.0)  # on a vertex, outside the bend: found by a CI run (two pieces equally near)
@example(30.0, -2.947885346015826e-12, 0.0)  # on a vertex, the piece before won the tie (a CI run)
def test_road_frame_round_trip_on_a_curve(s, d, dh):
    # a point given in the road frame maps back to itself; (s, d) itself may move to the other piece on the
    # inside of a bend, where two pieces' normals cross (documented in enu_to_road)
    x, y, h = frames.road_to_enu(ARC, s, d, dh)
    s2, d2, dh2 = frames.enu_to_road(ARC, x, y, h)
    x2, y2, h2 = frames.road_to_enu(ARC, s2, d2, dh2)
    assert (x2, y2) == pytest.approx((x, y), abs=1e-6)
    assert angle_diff(h2, h) < 1e-9
    assert abs(d2) == pytest.approx(ARC.distance(Point(x, y)), abs=1e-6)
    assert abs(s2 - s) < abs(d) * math.tan(math.radians(2.0)) + 1e-6  # at most one chord's bend apart


def test_road_frame_sign_convention():
    line = [(0.0, 0.0), (0.0, 10.0)]  # heading north
    assert frames.road_to_enu(line, 4.0, 1.0) == pytest.approx((-1.0, 4.0, math.pi / 2))  # d > 0: left = west
    assert frames.enu_to_road(line, 2.0, 3.0, 0.0) == pytest.approx((3.0, -2.0, -math.pi / 2))


@given(coords, coords, headings, coords, coords, headings)
def test_lot_frame_round_trip(x0, y0, h0, x, y, h):
    origin = (x0, y0, h0)
    xl, yl, hl = frames.enu_to_lot(origin, x, y, h)
    assert frames.lot_to_enu(origin, xl, yl, hl)[:2] == pytest.approx((x, y), abs=1e-6)
    assert angle_diff(frames.lot_to_enu(origin, xl, yl, hl)[2], h) < 1e-9
    vx, vy = frames.velocity_enu_to_lot(origin, x, y)
    assert frames.velocity_lot_to_enu(origin, vx, vy) == pytest.approx((x, y), abs=1e-6)


def test_lot_frame_puts_a_straight_segments_exit_on_the_x_axis():
    seg = networks.get("unmarked-road").segments[3]
    e = seg.exit_pose
    xl, yl, hl = frames.enu_to_lot((seg.entry.x, seg.entry.y, seg.entry.h), e.x, e.y, e.h)
    assert (xl, yl, hl) == pytest.approx((100.0, 0.0, 0.0), abs=1e-9)


# --- segment_road ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("seg_length", [25.0, 40.0, 100.0])
def test_segments_of_a_curve_tile_the_band_and_follow_the_heading(seg_length):
    segs = segment_road(ARC, left=2.0, right=-5.0, seg_length=seg_length)
    band = segment_road(ARC, left=2.0, right=-5.0, seg_length=ARC.length)[0].polygon
    assert segs[0].entry.x == pytest.approx(ARC.coords[0][0] + 1.5 * math.sin(0.4), abs=1e-9)
    assert sum(s.polygon.area for s in segs) == pytest.approx(band.area, rel=1e-6)
    # area of a band [r, l] along a curve: (l - r) L - sum kappa (l^2 - r^2) / 2 over the arcs
    turns = (60.0 / 50) - (40.0 / 40)
    assert band.area == pytest.approx(7.0 * ARC.length - turns * (4.0 - 25.0) / 2, rel=1e-4)
    for a, b in itertools.pairwise(segs):
        assert a.exit_pose == b.entry and a.s_end == b.s_start
        assert a.polygon.intersection(b.polygon).area < 1e-6
    for s in segs:
        assert s.polygon.is_valid and s.exit_width == pytest.approx(7.0)
        # the exit pose sits on the band's middle (d = -1.5) and heads along the road there
        s_e, d_e, dh = frames.enu_to_road(ARC, s.exit_pose.x, s.exit_pose.y, s.exit_pose.h)
        assert d_e == pytest.approx(-1.5, abs=1e-6) and s_e == pytest.approx(s.s_end, abs=0.05)
        assert angle_diff(dh, 0.0) < math.radians(1.01)  # within half a chord's turn
        assert s.polygon.exterior.distance(Point(s.exit_pose.x, s.exit_pose.y)) < 1e-6


def test_last_piece_shorter_than_the_av_is_merged():
    segs = segment_road(LineString([(0, 0), (203, 0)]), width=6.0, seg_length=100.0)
    assert [(s.s_start, s.s_end) for s in segs] == [(0.0, 100.0), (100.0, 203.0)]


def test_stepped_width_gives_a_stepped_polygon():
    line = LineString([(0, 0), (100, 0)])
    (seg,) = segment_road(
        line, left=0.0, right=lambda s: -3.5 if 40 <= s < 60 else -6.0, seg_length=100, breaks=(40, 60)
    )
    assert seg.polygon.area == pytest.approx(100 * 6 - 20 * 2.5, rel=1e-6)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"width": 2.0}, "narrower than the AV"),
        ({"left": 0.0, "right": lambda s: -2.0 if s > 50 else -6.0}, "narrower than the AV"),
        ({"width": 6.0, "seg_length": 3.0}, "shorter than the AV"),
        ({"width": 6.0, "left": 1.0}, "either width"),
        ({}, "needs width"),
    ],
)
def test_bad_roads_are_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        segment_road(LineString([(0, 0), (100, 0)]), **kwargs)


def test_band_wider_than_the_curve_radius_is_rejected():
    tight = reference_line([(20.0, 1 / 5)])  # 5 m radius, offset 8 m to the left
    with pytest.raises(ValueError, match="folds"):
        segment_road(tight, left=8.0, right=0.0, seg_length=20.0)


def test_network_factory_rejects_bad_input():
    line = reference_line([(300.0, 0.0)])
    with pytest.raises(ValueError, match="narrower than the AV"):
        road_network("x", line, width=2.2)
    with pytest.raises(ValueError, match="narrower than the AV"):
        road_network("x", line, narrowing=(100.0, 150.0, 2.0))
    with pytest.raises(ValueError, match="shorter than the AV"):
        road_network("x", line, segment_length=4.0)
    with pytest.raises(ValueError, match="layout"):
        road_network("x", line, layout="three-lane")
    with pytest.raises(ValueError, match="shoulder"):
        road_network("x", line, shoulder=(400.0,))
    with pytest.raises(ValueError, match="narrowing"):
        road_network("x", line, narrowing=(200.0, 100.0, 4.0))


# --- lot_view -------------------------------------------------------------------------------------------


@dataclass
class Car:
    id: str
    x: float
    y: float
    vx: float = 0.0
    vy: float = 0.0
    h: float = 0.0
    length: float = 4.5
    width: float = 1.8
    kind: str = "human"


SEG = networks.get("unmarked-road").segments[1]  # x in [100, 200], y in [-6, 0], exit middle (200, -3)


def test_goal_is_the_exit_middle_when_free():
    view = lot_view(SEG, [150.0, -3.0, 10.0, 0.0, 0.0], [])
    assert view.goal_free and view.goal == SEG.exit_pose and view.goal_offset == 0.0
    assert view.boundary.equals(SEG.polygon) and view.origin == SEG.entry and view.neighbours == ()


def test_goal_moves_beside_a_car_standing_on_the_exit():
    # a car on the right of the exit ([-5.4, -3.6]); the AV (1.8 m + 0.5 m margin) fits left of it only
    view = lot_view(SEG, [150.0, -3.0, 10.0, 0.0, 0.0], [Car("h1", 199.0, -4.5)])
    assert view.goal_free and view.goal.x == 200.0 and view.goal.h == 0.0
    assert view.goal.y - 0.9 - 0.5 >= -3.6 and view.goal.y <= -1.4 + 1e-9
    # the free offset closest to the middle: one sample step less would touch
    assert view.goal.y - 0.9 - 0.5 - 3.2 / 14 < -3.6
    # a car in the middle of a 6 m exit leaves no room for the AV with its margins on either side
    assert not lot_view(SEG, [150.0, -3.0, 10.0, 0.0, 0.0], [Car("h1", 199.0, -3.0)]).goal_free
    blocked = lot_view(SEG, [150.0, -3.0, 10.0, 0.0, 0.0], [Car("a", 199, -1.5), Car("b", 199, -4.5)])
    assert not blocked.goal_free and blocked.goal == SEG.exit_pose


def test_goal_avoids_where_a_neighbour_will_be():
    # a car 45 m before the exit at 9 m/s is on it when the AV (50 m away at 10 m/s) gets there
    ahead = Car("h2", 155.0, -4.0, vx=9.0)
    view = lot_view(SEG, [150.0, -3.0, 10.0, 0.0, 0.0], [ahead])
    assert view.goal_free and view.goal_offset > 0  # to the left of it
    standing = lot_view(SEG, [150.0, -3.0, 10.0, 0.0, 0.0], [Car("h3", 155.0, -4.0)])
    assert standing.goal_offset == 0.0  # standing 45 m back: not in the way at the exit


def test_neighbours_in_reach_nearest_first_with_velocities():
    others = [
        Car("far", 260.0, -3.0),
        Car("b", 160.0, 2.0, vx=-9.0, kind="human"),
        Car("a", 152.0, -5.0, kind="parked"),
    ]
    view = lot_view(SEG, [150.0, -3.0, 10.0, 0.0, 0.0], others, reach=60.0)
    assert [n.id for n in view.neighbours] == ["a", "b"]
    assert view.neighbours[1].vx == -9.0 and view.neighbours[0].kind == "parked"


def test_curved_segment_goal_follows_the_road():
    seg = networks.get("unmarked-curve").segments[3]
    view = lot_view(seg, [seg.entry.x, seg.entry.y, 5.0, 0.0, seg.entry.h], [])
    assert view.goal == seg.exit_pose and angle_diff(view.goal.h, seg.entry.h) > math.radians(20)


def test_goal_search_skips_only_obstacles_that_cannot_touch_a_candidate():
    """The bounding-circle prefilter of lot_view picks the goal every candidate-vs-obstacle test would pick."""
    import numpy as np
    import shapely

    from networks.geometry import footprints
    from networks.vtypes import AV_PARAMS as P

    rng = np.random.default_rng(4)
    hits = 0
    for seg in (SEG, networks.get("unmarked-curve").segments[3]):
        e = seg.exit_pose
        for _ in range(150):
            n = int(rng.integers(1, 6))
            cars = [
                Car(f"c{i}", e.x + rng.normal(0, 8), e.y + rng.normal(0, 4), rng.normal(0, 3), rng.normal(0, 1),
                    float(rng.uniform(-math.pi, math.pi)), float(rng.uniform(2, 12)), float(rng.uniform(1.5, 2.6)))
                for i in range(n)
            ]
            av = [e.x - 30 * math.cos(e.h), e.y - 30 * math.sin(e.h), 8.0, 0.0, e.h]
            view = lot_view(seg, av, cars)
            # every obstacle, every candidate: the search without the prefilter
            t = min(10.0, 30.0 / 8.0)
            nb = np.array([(c.x, c.y, c.vx, c.vy, c.h, c.length, c.width) for c in cars])
            obstacles = np.concatenate([
                footprints(nb[:, 0], nb[:, 1], nb[:, 4], nb[:, 5], nb[:, 6]),
                footprints(nb[:, 0] + nb[:, 2] * t, nb[:, 1] + nb[:, 3] * t, nb[:, 4], nb[:, 5], nb[:, 6]),
            ])
            half = max(0.0, seg.exit_width / 2 - P.width / 2 - 0.5)
            offsets = sorted(np.linspace(-half, half, 15).tolist(), key=lambda o: (abs(o), o))
            nx, ny = -math.sin(e.h), math.cos(e.h)
            free = [o for o in offsets if not shapely.intersects(
                footprints(e.x + o * nx, e.y + o * ny, e.h, P.length + 1.0, P.width + 1.0)[0], obstacles).any()]
            assert view.goal_free == bool(free)
            assert view.goal_offset == (free[0] if free else 0.0)
            hits += free[:1] != offsets[:1]
    assert hits > 20  # the obstacles moved the goal often enough to mean something
