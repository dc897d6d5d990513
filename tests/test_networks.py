"""networks/: geometry, cached netconvert builds, and the built files in real libsumo."""

from __future__ import annotations

import itertools
import math
import statistics
import xml.etree.ElementTree as ET
from pathlib import Path

import libsumo
import pytest

import networks
from cosim.core import frames
from networks.demand import BACKLOG_WARN, HUMAN_TYPES, Flow, Parked, insertion_backlog, write_routes
from networks.network import sumo_binary
from networks.road import unmarked_road

BUILTINS = [
    "parking-10x6",
    "parking-6x4",
    "parking-busy",
    "unmarked-bottleneck",
    "unmarked-curve",
    "unmarked-road",
    "unmarked-road-long",
    "unmarked-two-way",
]


def start(built: networks.BuiltNetwork, routes: Path) -> None:
    cmd = [str(sumo_binary("sumo")), *built.sumo_args(), "-r", str(routes), "--step-length", "0.1"]
    libsumo.start([*cmd, "--no-step-log", "true", "--no-warnings", "true", "--seed", "3"])


def centre(veh: str) -> tuple[float, float, float]:
    """Centre of a SUMO vehicle and its ENU heading (SUMO: front bumper, compass degrees)."""
    x, y = libsumo.vehicle.getPosition(veh)
    h = math.radians(90.0 - libsumo.vehicle.getAngle(veh))
    half = libsumo.vehicle.getLength(veh) / 2
    return x - half * math.cos(h), y - half * math.sin(h), h


def angle_diff(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("netcache")


# --- registry -------------------------------------------------------------------------------------------


def test_names_are_the_builtins_sorted():
    assert networks.names() == BUILTINS


def test_unknown_name_lists_the_known_ones():
    with pytest.raises(KeyError, match="parking-6x4"):
        networks.get("no-such-net")


@pytest.mark.parametrize("name", BUILTINS)
def test_network_fields_are_consistent(name):
    net = networks.get(name)
    assert net.name == name and "\n" not in net.description
    if net.kind == "lot":
        assert net.lot is not None and net.segments == () and net.lateral_resolution is None
    else:
        assert net.lot is None and net.segments and net.lateral_resolution > 0
    edges = {e.id for e in net.source.edges}
    assert set(net.av_route) <= edges
    for o, d in net.flows_from_to.values():
        assert o in edges and d in edges


def test_builtin_dimensions():
    assert len(networks.get("parking-6x4").lot.spots) == 6
    assert len(networks.get("parking-10x6").lot.spots) == 10
    road = networks.get("unmarked-road")
    minx, miny, maxx, maxy = road.boundary.bounds
    assert maxx - minx >= 1000.0
    assert 5.5 <= (maxy - miny) / 2 <= 7.0  # one wide lane per direction
    assert all(e.width == (maxy - miny) / 2 for e in road.source.edges)
    assert all(
        math.dist(*[(n.x, n.y) for n in road.source.nodes if n.id in (e.from_node, e.to_node)]) <= 100.0
        for e in road.source.edges
    )


# --- geometry -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["parking-6x4", "parking-10x6"])
def test_spots_inside_boundary_and_disjoint(name):
    lot = networks.get(name).lot
    for s in lot.spots:
        assert lot.boundary.buffer(1e-9).contains(s.polygon())
    for a, b in itertools.combinations(lot.spots, 2):
        assert a.polygon().intersection(b.polygon()).area < 1e-9
    # the aisle lies between the rows, clear of every spot
    for s in lot.spots:
        assert abs(s.y - lot.aisle_y) >= lot.aisle_width / 2 + s.depth / 2 - 1e-9


@pytest.mark.parametrize("segment_length", [100.0, 75.0])
def test_segments_tile_the_road_in_order(segment_length):
    road = unmarked_road(segment_length=segment_length)
    segs = road.segments
    lane = road.boundary.bounds
    assert segs[0].entry.x == lane[0] and segs[-1].exit_pose.x == lane[2]
    assert [s.index for s in segs] == list(range(len(segs)))
    total = 0.0
    for a, b in itertools.pairwise(segs):
        assert a.exit_pose == b.entry
        assert a.s_end == b.s_start
        assert a.polygon.intersection(b.polygon).area < 1e-9
        assert b.polygon.exterior.distance(_point(a.exit_pose)) < 1e-9  # exit lies on the next one's edge
        assert a.exit_width == pytest.approx(a.polygon.bounds[3] - a.polygon.bounds[1])
    for s in segs:
        assert road.boundary.buffer(1e-9).contains(s.polygon)
        assert s.exit_pose.h == 0.0 and s.polygon.bounds[3] <= 0.0  # eastbound half
        total += s.polygon.area
    assert total == pytest.approx(road.boundary.area / 2)


def _point(p):
    from shapely.geometry import Point

    return Point(p.x, p.y)


# --- build and cache ------------------------------------------------------------------------------------


def test_second_build_reuses_and_changed_source_rebuilds(tmp_path):
    net = unmarked_road(length=300.0)
    first = net.build(tmp_path)
    mtime = first.net_file.stat().st_mtime_ns
    again = unmarked_road(length=300.0).build(tmp_path)
    assert again == first and again.net_file.stat().st_mtime_ns == mtime
    changed = unmarked_road(length=300.0, lane_width=5.5).build(tmp_path)
    assert changed.net_file != first.net_file and changed.net_file.exists()
    assert first.net_file.stat().st_mtime_ns == mtime  # the old build stays for whoever uses it


def test_incomplete_build_dir_is_rebuilt(tmp_path):
    net = unmarked_road(length=200.0)
    built = net.build(tmp_path)
    (built.net_file.parent / "BUILT").unlink()
    built.net_file.unlink()
    assert net.build(tmp_path).net_file.exists()


def test_cache_dir_from_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("COSIM_CACHE", str(tmp_path / "envcache"))
    built = unmarked_road(length=200.0).build()
    assert built.net_file.is_relative_to(tmp_path / "envcache")


def test_net_coordinates_equal_our_geometry(cache):
    road = networks.get("unmarked-road")
    root = ET.parse(road.build(cache).net_file).getroot()
    w = road.source.edges[0].width
    shapes = {ln.get("id"): ln.get("shape") for ln in root.iter("lane")}
    assert shapes["e0_0"] == f"0.00,{-w / 2:.2f} 100.00,{-w / 2:.2f}"
    assert shapes["w0_0"].endswith(f"900.00,{w / 2:.2f}")
    lot = networks.get("parking-6x4")
    root = ET.parse(lot.build(cache).net_file).getroot()
    (aisle,) = [ln for ln in root.iter("lane") if ln.get("id") == "aisle_0"]
    y = lot.lot.aisle_y
    assert aisle.get("shape") == f"0.00,{y:.2f} 21.00,{y:.2f}"
    assert float(aisle.get("width")) == lot.lot.aisle_width


def test_sumo_args(cache):
    lot = networks.get("parking-6x4").build(cache)
    args = lot.sumo_args()
    assert args[:2] == ["-n", str(lot.net_file)] and "--lateral-resolution" not in args
    assert args[args.index("--additional-files") + 1] == str(lot.additional_files[0])
    road = networks.get("unmarked-road").build(cache).sumo_args()
    assert road[road.index("--lateral-resolution") + 1] == "0.75" and "--additional-files" not in road


# --- in SUMO --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_loads_and_runs_in_libsumo(name, cache, tmp_path):
    net = networks.get(name)
    built = net.build(cache)
    parked = [Parked(s.id) for s in net.lot.spots[:2]] if net.lot else []
    flows = [Flow("car", r, 600.0) for r in net.flows_from_to]
    routes = write_routes(tmp_path / "r.rou.xml", net, flows, parked, seed=1)
    start(built, routes)
    departed: set[str] = set()
    # the AV goes wherever the plant puts it: the lot's aisle, the middle of the eastbound lane
    x, y = (10.0, net.lot.aisle_y) if net.lot else (500.0, -3.0)
    # A unique id per session: libsumo 1.28 segfaults when a new session adds a vehicle with the id of one
    # that was moveToXY'd among human traffic in an earlier session of the same process.
    av = f"av_{name}"
    try:
        libsumo.vehicle.add(av, "av_route", typeID="av")
        for k in range(300):
            libsumo.simulationStep()
            departed.update(libsumo.simulation.getDepartedIDList())
            if k >= 10:
                libsumo.vehicle.moveToXY(av, "", -1, x + 2.25, y, 90.0, keepRoute=2)
        assert av in departed and libsumo.vehicle.getPosition(av) == pytest.approx((x + 2.25, y))
        assert libsumo.vehicletype.getLength("av") == 4.5 and libsumo.vehicletype.getWidth("av") == 1.8
        assert any(v.startswith("flow") for v in departed)
        if net.lot is not None:
            assert set(libsumo.parkingarea.getIDList()) == {f"pa_{s.id}" for s in net.lot.spots}
            assert {v for v in departed if v.startswith("parked_")} == {f"parked_{p.spot}" for p in parked}
    finally:
        libsumo.close()


@pytest.mark.parametrize("name", ["parking-6x4", "parking-10x6"])
def test_parked_cars_stand_in_their_spots_within_5_steps(name, cache, tmp_path):
    net = networks.get(name)
    parked = [Parked(s.id) for s in net.lot.spots]  # every spot taken: the hardest case for insertion
    routes = write_routes(tmp_path / "p.rou.xml", net, [], parked, seed=0)
    start(net.build(cache), routes)
    try:
        for _ in range(5):
            libsumo.simulationStep()
        assert len(libsumo.vehicle.getIDList()) == len(parked)
        for p in parked:
            veh = f"parked_{p.spot}"
            spot = net.lot.spot(p.spot)
            x, y, h = centre(veh)
            assert libsumo.vehicle.isStoppedParking(veh)
            assert math.hypot(x - spot.x, y - spot.y) < 0.5, (veh, x, y, spot)
            assert angle_diff(h, spot.h) < 1e-6  # front-in
            assert net.lot.boundary.contains(_point_xy(x, y))
        for _ in range(100):  # and they stay
            libsumo.simulationStep()
        assert all(libsumo.vehicle.isStoppedParking(f"parked_{p.spot}") for p in parked)
    finally:
        libsumo.close()


def _point_xy(x, y):
    from shapely.geometry import Point

    return Point(x, y)


def test_road_inserts_every_type_laterally_free(cache, tmp_path):
    net = networks.get("unmarked-road")
    rates = {"car": 1800.0, "truck": 400.0, "motorcycle": 900.0, "bicycle": 600.0}
    flows = [Flow(t, r, v) for r in ("east", "west") for t, v in rates.items()]
    routes = write_routes(tmp_path / "f.rou.xml", net, flows, [], seed=2)
    start(net.build(cache), routes)
    seen_types: set[str] = set()
    lat: dict[str, list[float]] = {t: [] for t in rates}
    west_edges = {e.id for e in net.source.edges if e.id.startswith("w")}
    try:
        for k in range(600):
            libsumo.simulationStep()
            if k % 50 != 49:
                continue
            for v in libsumo.vehicle.getIDList():
                t = libsumo.vehicle.getTypeID(v)
                seen_types.add(t)
                lat[t].append(libsumo.vehicle.getLateralLanePosition(v))
                x, y, _ = centre(v)
                assert net.boundary.buffer(0.5).contains(_point_xy(x, y)), (v, x, y)
                assert (y > 0) == (libsumo.vehicle.getRoute(v)[0] in west_edges)  # keeps its half
    finally:
        libsumo.close()
    assert seen_types == set(rates)
    for t, values in lat.items():
        assert len(values) >= 5, t
        # varied lateral positions inside the 6 m lane, not one file down the middle
        assert statistics.pstdev(values) > 0.3, (t, statistics.pstdev(values))
        assert len({round(v) for v in values}) >= 3, t


# --- demand validation ----------------------------------------------------------------------------------


def test_write_routes_rejects_bad_demand(tmp_path):
    lot, road = networks.get("parking-6x4"), networks.get("unmarked-road")
    with pytest.raises(ValueError, match="type"):
        write_routes(tmp_path / "x", road, [Flow("tram", "east", 10)], [], 0)
    with pytest.raises(ValueError, match="route"):
        write_routes(tmp_path / "x", road, [Flow("car", "north", 10)], [], 0)
    with pytest.raises(ValueError, match="vehs_per_hour"):
        write_routes(tmp_path / "x", road, [Flow("car", "east", 0)], [], 0)
    with pytest.raises(ValueError, match="lot"):
        write_routes(tmp_path / "x", road, [], [Parked("B0")], 0)
    with pytest.raises(KeyError, match="B0"):
        write_routes(tmp_path / "x", lot, [], [Parked("Z9")], 0)
    with pytest.raises(ValueError, match="two parked"):
        write_routes(tmp_path / "x", lot, [], [Parked("B0"), Parked("B0")], 0)
    with pytest.raises(ValueError, match="does not fit"):
        write_routes(tmp_path / "x", lot, [], [Parked("B0", "truck")], 0)


def test_write_routes_is_deterministic_per_seed(tmp_path):
    road = networks.get("unmarked-road")
    flows = [Flow("car", "east", 900), Flow("truck", "west", 100)]
    a = write_routes(tmp_path / "a.xml", road, flows, [], 5).read_text()
    b = write_routes(tmp_path / "b.xml", road, flows, [], 5).read_text()
    c = write_routes(tmp_path / "c.xml", road, flows, [], 6).read_text()
    assert a == b and a.split("\n", 1)[1] != c.split("\n", 1)[1]
    root = ET.fromstring(a.split("\n", 1)[1])
    types = {t.get("id"): t for t in root.iter("vType")}
    assert set(types) >= set(HUMAN_TYPES) | {"av"}
    for name, t in HUMAN_TYPES.items():
        assert float(types[name].get("length")) == t.length and types[name].get("latAlignment") == "arbitrary"
    assert types["av"].get("color") and types["av"].get("vClass") == "passenger"
    (route,) = [r for r in root.iter("route") if r.get("id") == "av_route"]
    assert route.get("edges").split() == list(road.av_route)


# --- the roads and the busy lot of issue 5 -------------------------------------------------------------

MIXED = {"car": 900.0, "truck": 150.0, "motorcycle": 450.0, "bicycle": 300.0}


def _run_mixed(net, cache, tmp_path, steps, parked=()):
    flows = [Flow(t, r, v) for r in net.flows_from_to for t, v in MIXED.items()]
    start(net.build(cache), write_routes(tmp_path / "m.rou.xml", net, flows, list(parked), seed=4))
    types, lat, xy = set(), [], []
    try:
        for k in range(steps):
            libsumo.simulationStep()
            if k % 50 == 49:
                for v in libsumo.vehicle.getIDList():
                    types.add(libsumo.vehicle.getTypeID(v))
                    if v.startswith("flow"):
                        lat.append(libsumo.vehicle.getLateralLanePosition(v))
                        xy.append((v, *centre(v)[:2]))
        backlog = insertion_backlog(libsumo)
        stopped = {
            v: (centre(v), libsumo.vehicle.isStopped(v)) for v in libsumo.vehicle.getIDList() if v.startswith("parked_")
        }
    finally:
        libsumo.close()
    return types, lat, xy, backlog, stopped


@pytest.mark.parametrize("name", ["unmarked-curve", "unmarked-bottleneck", "unmarked-two-way"])
def test_new_roads_carry_every_type_spread_laterally(name, cache, tmp_path):
    net = networks.get(name)
    parked = [Parked(r.spot.id) for r in net.roadside]
    types, lat, xy, backlog, stopped = _run_mixed(net, cache, tmp_path, 900, parked)
    assert set(MIXED) <= types and backlog == {}
    assert statistics.pstdev(lat) > 0.5 and len({round(v) for v in lat}) >= 4
    road = net.boundary.buffer(0.5)
    assert all(road.contains(_point_xy(x, y)) for _, x, y in xy)
    for r in net.roadside:  # shoulder-parked cars stand where the network says, on the lane
        (x, y, _), is_stopped = stopped[f"parked_{r.spot.id}"]
        assert is_stopped and math.hypot(x - r.spot.x, y - r.spot.y) < 0.3
    if name == "unmarked-two-way":  # one carriageway: each direction keeps right but may use all of it
        east = [y for v, _, y in xy if "_east" in v]
        west = [y for v, _, y in xy if "_west" in v]
        assert statistics.mean(east) < -1.0 < 1.0 < statistics.mean(west)
        assert max(east) > -1.0 or min(west) < 1.0


def test_curve_lanes_follow_the_reference_line(cache):
    net = networks.get("unmarked-curve")
    root = ET.parse(net.build(cache).net_file).getroot()
    for ln in root.iter("lane"):
        if ln.get("id", "").startswith(("e", "w")):
            side = -1 if ln.get("id").startswith("e") else 1
            for p in ln.get("shape").split():
                x, y = map(float, p.split(","))
                # lane centres 3 m right (eastbound) / left (westbound) of the line, within chord error
                _, d, _ = frames.enu_to_road(net.reference_line, x, y)
                assert d == pytest.approx(3.0 * side, abs=0.05)


def test_parking_busy_visitors_park_and_leave(cache, tmp_path):
    net = networks.get("parking-busy")
    flows = [Flow("car", "visit", 600.0, park_s=20.0), Flow("motorcycle", "visit", 120.0, park_s=20.0)]
    routes = write_routes(tmp_path / "v.rou.xml", net, flows, [Parked("T2")], seed=1)
    start(net.build(cache), routes)
    visitor_areas = set(net.visits["visit"].areas)
    parked_in: dict[str, str] = {}
    try:
        for _ in range(1500):
            libsumo.simulationStep()
            for v in libsumo.vehicle.getIDList():
                if v.startswith("flow") and libsumo.vehicle.isStoppedParking(v):
                    parked_in[v] = libsumo.vehicle.getStops(v)[0].stoppingPlaceID
        running = set(libsumo.vehicle.getIDList())
        backlog = insertion_backlog(libsumo)
    finally:
        libsumo.close()
    left = [v for v in parked_in if v not in running]
    assert len(parked_in) >= 10 and len(left) >= 8, (len(parked_in), len(left))  # 14 and 11 measured
    assert set(parked_in.values()) <= visitor_areas - {"pa_T2"} and len(set(parked_in.values())) >= 3
    assert backlog == {}


def test_insertion_backlog_reports_demand_sumo_cannot_insert(cache, tmp_path):
    net = unmarked_road(length=200.0)
    routes = write_routes(tmp_path / "b.rou.xml", net, [Flow("truck", "east", 20000.0)], [], seed=0)
    start(net.build(cache), routes)
    try:
        for _ in range(300):
            libsumo.simulationStep()
        backlog = insertion_backlog(libsumo)
    finally:
        libsumo.close()
    assert backlog.get("flow0_truck_east", 0) > BACKLOG_WARN


def test_roadside_and_visit_demand_validation(tmp_path):
    road, busy = networks.get("unmarked-bottleneck"), networks.get("parking-busy")
    with pytest.raises(KeyError, match="P0"):
        write_routes(tmp_path / "x", road, [], [Parked("P7")], 0)
    with pytest.raises(ValueError, match="visiting route"):
        write_routes(tmp_path / "x", road, [Flow("car", "east", 10, park_s=5.0)], [], 0)
    with pytest.raises(ValueError, match="park_s"):
        write_routes(tmp_path / "x", busy, [Flow("car", "visit", 10, park_s=-1.0)], [], 0)


def test_one_footprint_is_the_vectorised_footprint():
    """vehicle_polygon (one vehicle, math) and footprints (arrays, numpy) build the same rectangle."""
    import numpy as np
    import shapely

    from networks.geometry import footprints, vehicle_polygon

    rng = np.random.default_rng(5)
    a = np.column_stack([rng.normal(0, 500, (300, 2)), rng.uniform(-4, 4, 300), rng.uniform(0.5, 20, (300, 2))])
    one = shapely.get_coordinates([vehicle_polygon(*row) for row in a.tolist()])
    np.testing.assert_allclose(one, shapely.get_coordinates(footprints(*a.T)), rtol=0, atol=1e-9)
    p = vehicle_polygon(1.0, 2.0, math.pi / 2, 4.0, 2.0)
    assert p.is_valid and p.area == pytest.approx(8.0) and p.bounds == pytest.approx((0.0, 0.0, 2.0, 4.0))
