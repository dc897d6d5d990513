"""SUMO networks as places: unmarked rebuild, routes, junction segments, demand, bad input, junction scenes.

Real netgenerate and netconvert builds, real libsumo runs (through ``cosim run``).
"""

import json
import math
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import networks
from networks.demand import Flow, flow_problem, write_routes
from networks.network import sumo_binary
from networks.sumonet import RoadGraph, route_segments, unmarked_net

NETGENERATE = {
    "grid": ["--grid", "--grid.number", "4", "--grid.length", "100", "--default.lanenumber", "2"],
    "spider": ["--spider", "--spider.arm-number", "5", "--spider.circle-number", "3", "--spider.space-radius", "60"],
    "rand": ["--rand", "--rand.iterations", "60", "--seed", "3", "--rand.min-distance", "40"],
    "grid-tls": ["--grid", "--grid.number", "3", "--grid.length", "120", "--default.lanenumber", "2",
                 "--tls.guess", "true", "--sidewalks.guess", "true"],
}  # fmt: skip


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
    d = tmp_path_factory.mktemp("nets")
    for kind, args in NETGENERATE.items():
        subprocess.run([str(sumo_binary("netgenerate")), *args, "-o", str(d / f"{kind}.net.xml")], check=True,
                       capture_output=True)  # fmt: skip
    return d


def lanes_of(net_file):
    root = ET.parse(net_file).getroot()
    return {e.get("id"): e.findall("lane") for e in root.iter("edge") if e.get("function") != "internal"}


def test_unmarked_merges_each_edges_lanes_and_is_cached(nets, tmp_path):
    before = lanes_of(nets / "grid.net.xml")
    out = unmarked_net("grid", nets / "grid.net.xml", tmp_path / "cache")
    after = lanes_of(out)
    assert set(after) == set(before)
    for eid, lanes in after.items():
        assert len(lanes) == 1
        assert float(lanes[0].get("width")) == pytest.approx(sum(float(ln.get("width", "3.2")) for ln in before[eid]))
    stamp = out.stat().st_mtime_ns
    assert unmarked_net("grid", nets / "grid.net.xml", tmp_path / "cache") == out
    assert out.stat().st_mtime_ns == stamp  # reused, not rebuilt


def chain_ok(segs):
    for a, b in zip(segs, segs[1:], strict=False):
        assert a.exit_pose == b.entry  # the exit of each segment is exactly the entry of the next
    for s in segs:
        assert s.polygon.is_valid and s.polygon.area > 0
        for p in (s.entry, s.exit_pose):  # entry and exit lie on the polygon's edge
            assert s.polygon.exterior.distance(__import__("shapely").Point(p.x, p.y)) < 1e-3
    kinds = [s.kind for s in segs]
    assert kinds[0] == kinds[-1] == "edge"
    assert all(not (a == b == "junction") for a, b in zip(kinds, kinds[1:], strict=False))
    assert [s.index for s in segs] == list(range(len(segs)))


@pytest.mark.parametrize("kind", list(NETGENERATE))
def test_netgenerate_networks_load_and_segment(nets, tmp_path, kind):
    built = unmarked_net(kind, nets / f"{kind}.net.xml", tmp_path / "cache")
    g = RoadGraph(built)
    edges = g.edge_ids()
    routes = 0
    for a in edges[:: max(1, len(edges) // 6)]:
        for b in edges[::-1][:: max(1, len(edges) // 6)]:
            path = g.route(a, b) if a != b else None
            if path and len(path) > 1:
                segs = route_segments(g, path)
                chain_ok(segs)
                assert sum(s.kind == "junction" for s in segs) == len(path) - 1
                routes += 1
    assert routes >= 3


@pytest.fixture(scope="module")
def grid_graph(nets, tmp_path_factory):
    return RoadGraph(unmarked_net("grid", nets / "grid.net.xml", tmp_path_factory.mktemp("c")))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.integers(0, 10_000), st.sampled_from([10.0, 35.0, 50.0, 200.0]))
def test_junction_segments_chain_exactly_on_random_grid_routes(grid_graph, i, j, seg_len):
    edges = grid_graph.edge_ids()
    a, b = edges[i % len(edges)], edges[j % len(edges)]
    path = grid_graph.route(a, b)
    if not path:
        return
    segs = route_segments(grid_graph, path, max(seg_len, 4.5))
    chain_ok(segs)
    junctions = [s for s in segs if s.kind == "junction"]
    assert [(s.extra["from"], s.extra["to"]) for s in junctions] == list(zip(path, path[1:], strict=False))
    # a junction segment leaves onto its outgoing edge: its exit heading is that edge's heading there
    for s in junctions:
        line = grid_graph.centre_line(s.extra["to"])
        (x0, y0), (x1, y1) = line.coords[0], line.coords[1]
        assert math.isclose(math.cos(s.exit_pose.h - math.atan2(y1 - y0, x1 - x0)), 1.0, abs_tol=1e-6)


def sumo_toml(net_file, extra="", av='from = "A0B0"\nto = "C2C3"'):
    return f"""
name = "grid-run"
steps = 40
[network]
kind = "sumo"
net_file = "{net_file}"
{av}
routes = {{ across = ["A1B1", "C1D1"] }}
{extra}
[[av]]
id = "av0"
goal = "exit"
[[flow]]
type = "car"
from = "D2C2"
to = "B2A2"
vehs_per_hour = 600
[[flow]]
type = "bicycle"
route = "across"
vehs_per_hour = 200
"""


def cosim_run(tmp_path, path, *extra):
    return subprocess.run(
        [sys.executable, "-m", "cosim", "run", str(path), "--out", str(tmp_path / "out"), *extra],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip


def test_sumo_table_parses_and_builds(nets, tmp_path):
    shutil.copy(nets / "grid.net.xml", tmp_path / "town.net.xml")
    net = networks.resolve(
        {"kind": "sumo", "net_file": "town.net.xml", "from": "A0B0", "to": "C2C3", "lateral_resolution": 0.5},
        str(tmp_path / "s.toml"),
    )
    assert net.kind == "road" and net.av_route[0] == "A0B0" and net.av_route[-1] == "C2C3"
    assert net.build().lateral_resolution == 0.5
    assert sum(s.kind == "junction" for s in net.segments) == len(net.av_route) - 1
    assert net.boundary.geom_type == "Polygon"
    for s in net.segments:
        assert net.boundary.buffer(1e-3).contains(s.polygon)
    assert flow_problem(net, Flow("car", "", 100.0, ends=("A0B0", "C2C3"))) is None
    assert flow_problem(net, Flow("car", "", 100.0, ends=("A0B0", "ZZ")))[0] == "to"


def test_random_trips_are_seeded(nets, tmp_path):
    shutil.copy(nets / "grid.net.xml", tmp_path / "town.net.xml")
    trips = {"period": 2.0, "types": ["car", "truck", "motorcycle", "bicycle"], "end": 200.0}
    table = {"kind": "sumo", "net_file": "town.net.xml", "from": "A0B0", "to": "C2C3", "random_trips": trips}
    net = networks.resolve(table, str(tmp_path / "s.toml"))
    a, b, c = (write_routes(tmp_path / f"{n}.rou.xml", net, [], [], seed).read_text()
               for n, seed in (("a", 1), ("b", 1), ("c", 2)))  # fmt: skip
    assert a.count("<trip ") >= 50 and a == b and a != c
    assert all(f'type="{t}"' in a for t in ("car", "truck", "motorcycle", "bicycle"))


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["reference", "sumo"])
def test_sumo_scenario_runs(nets, tmp_path, controller):
    shutil.copy(nets / "grid.net.xml", tmp_path / "town.net.xml")
    (tmp_path / "s.toml").write_text(sumo_toml("town.net.xml", "[network.random_trips]\nperiod = 1.0"))
    r = cosim_run(tmp_path, tmp_path / "s.toml", "--controller", controller)
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["steps"] == 40 and s["fallback_steps"] == 0 and s["humans"] > 0
    assert s["segments_total"] == len(networks.resolve(
        json.loads((tmp_path / "out" / "config.json").read_text())["scenario"]["network"], str(tmp_path / "s.toml")
    ).segments)  # fmt: skip
    assert s["avs"][0]["av_speed_mps"] > 1.0  # it drives


BAD = [
    ("net_file", lambda t: t.replace('net_file = "town.net.xml"\n', ""), "missing field 'network.net_file'"),
    ("net_file", lambda t: t.replace("town.net.xml", "nowhere.net.xml"), "'network.net_file' = 'nowhere.net.xml'"),
    ("from", lambda t: t.replace('from = "A0B0"', 'from = "Z9Z9"'), "'network.from' = 'Z9Z9'"),
    ("route", lambda t: t.replace('from = "A0B0"\nto = "C2C3"', 'route = ["A0B0", "C2C3"]'), "'network.route[1]'"),
    ("flow", lambda t: t.replace('from = "D2C2"', 'from = "Q1Q2"'), "'flow[0].from' = 'Q1Q2'"),
    ("routes", lambda t: t.replace('["A1B1", "C1D1"]', '["A1B1", "nope"]'), "'network.routes.across'"),
]


@pytest.mark.parametrize(("name", "edit", "needle"), BAD, ids=[b[0] + str(i) for i, b in enumerate(BAD)])
def test_bad_sumo_input_is_one_line_exit_2(nets, tmp_path, name, edit, needle):
    shutil.copy(nets / "grid.net.xml", tmp_path / "town.net.xml")
    path = tmp_path / "s.toml"
    path.write_text(edit(sumo_toml("town.net.xml")))
    r = cosim_run(tmp_path, path, "--controller", "reference", "--steps", "5")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and needle in lines[0], r.stderr


def test_no_route_between_from_and_to_is_one_line_exit_2(tmp_path):
    from networks.junctions import merge

    shutil.copy(merge("merge"), tmp_path / "m.net.xml")  # one-way: nothing leads back to the ramp
    path = tmp_path / "s.toml"
    path.write_text('[network]\nkind = "sumo"\nnet_file = "m.net.xml"\nunmarked = false\nfrom = "ME"\nto = "RM"\n'
                    '[[av]]\nid = "av0"\ngoal = "exit"\n')  # fmt: skip
    r = cosim_run(tmp_path, path, "--controller", "reference", "--steps", "5")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "'network.to' = 'RM'" in lines[0] and "no route" in lines[0], r.stderr


SCENES = ["unmarked-crossroads", "unmarked-t-junction", "unmarked-roundabout", "unmarked-merge", "unmarked-town"]


@pytest.mark.parametrize("turn", ["left", "straight", "right"])
def test_crossroads_turn_picks_the_exit(turn):
    net = networks.resolve({"kind": "crossroads", "turn": turn}, "x.toml")
    assert net.av_route == ("SC", {"left": "CW", "straight": "CN", "right": "CE"}[turn])
    (j,) = [s for s in net.segments if s.kind == "junction"]
    want = {"left": math.pi, "straight": math.pi / 2, "right": 0.0}[turn]
    assert math.isclose(math.cos(j.exit_pose.h - want), 1.0, abs_tol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["reference", "sumo"])
@pytest.mark.parametrize("scene", SCENES)
def test_junction_scenes_start_and_drive(tmp_path, scene, controller):
    r = cosim_run(tmp_path, scene, "--controller", controller, "--steps", "80")
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["steps"] == 80 and s["fallback_steps"] == 0
    assert s["avs"][0]["av_speed_mps"] > 1.0  # it drives
    scen = json.loads((tmp_path / "out" / "config.json").read_text())["scenario"]
    types = {f["type"] for f in scen["flows"]} | set(scen["network"].get("random_trips", {}).get("types", []))
    assert types == {"car", "truck", "motorcycle", "bicycle"}


def test_plot_draws_sumo_networks_and_tables(tmp_path):
    from networks.plot import EXAMPLES, plot_network

    for name, table in [("t", {"kind": "t-junction", "turn": "right"}), *EXAMPLES.items()]:
        png = plot_network(networks.resolve(table, f"{name}.toml"), tmp_path / f"{name}.png")
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


AV_BAD = [
    ("edge not in the network", 'from = "Z9Z9"\nto = "C2C3"', "'av[1].from' = 'Z9Z9'"),
    ("route edge not in the network", 'route = ["A0B0", "nope"]', "'av[1].route[1]' = 'nope'"),
    ("route edges not connected", 'route = ["A0B0", "C2C3"]', "'av[1].route[1]' = 'C2C3'"),
    ("both route and from/to", 'route = ["A0B0"]\nfrom = "A0B0"\nto = "C2C3"', "'av[1].route'"),
    ("from without to", 'from = "A0B0"', "missing field 'av[1].to'"),
]


@pytest.mark.parametrize(("case", "fields", "needle"), AV_BAD, ids=[b[0] for b in AV_BAD])
def test_bad_av_route_is_one_line_exit_2(nets, tmp_path, case, fields, needle):
    shutil.copy(nets / "grid.net.xml", tmp_path / "town.net.xml")
    path = tmp_path / "s.toml"
    path.write_text(sumo_toml("town.net.xml") + f'[[av]]\nid = "av1"\ngoal = "exit"\n{fields}\n')
    r = cosim_run(tmp_path, path, "--controller", "reference", "--steps", "5")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and needle in lines[0], r.stderr


def test_av_route_needs_a_sumo_network_and_a_route(tmp_path):
    from networks.junctions import merge

    path = tmp_path / "road.toml"
    path.write_text('network = "unmarked-road"\n[[av]]\nid = "av0"\ngoal = "exit"\nfrom = "a"\nto = "b"\n')
    r = cosim_run(tmp_path, path, "--controller", "reference", "--steps", "5")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "'av[0].from' = 'a'" in lines[0] and "SUMO network" in lines[0]
    shutil.copy(merge("merge"), tmp_path / "m.net.xml")  # one-way: nothing leads back to the ramp
    path = tmp_path / "m.toml"
    path.write_text('[network]\nkind = "sumo"\nnet_file = "m.net.xml"\nunmarked = false\nroute = ["RM", "ME"]\n'
                    '[[av]]\nid = "av0"\ngoal = "exit"\nfrom = "ME"\nto = "RM"\n')  # fmt: skip
    r = cosim_run(tmp_path, path, "--controller", "reference", "--steps", "5")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "'av[0].to' = 'RM'" in lines[0] and "no route" in lines[0]


def test_av_routes_get_their_own_segments():
    from cosim.run.setup import with_av_routes
    from cosim.scenario import parse

    text = ('[network]\nkind = "crossroads"\nturn = "left"\n[[av]]\nid = "av0"\ngoal = "exit"\n'
            '[[av]]\nid = "av1"\ngoal = "exit"\nfrom = "EC"\nto = "CN"\n'
            '[[av]]\nid = "av2"\ngoal = "exit"\nroute = ["WC", "CE"]\n')  # fmt: skip
    from cosim.scenario import tomllib

    scen = parse(tomllib.loads(text), "x.toml")
    net = with_av_routes(scen, networks.resolve(scen.network, "x.toml"))
    assert net.route_of("av0") == ("SC", "CW") and net.route_of("av1") == ("EC", "CN")
    assert net.route_of("av2") == ("WC", "CE") and net.segments_of("av0") is net.segments
    for a in ("av1", "av2"):
        segs = net.segments_of(a)
        (j,) = [s for s in segs if s.kind == "junction"]
        assert j.extra["from"] == net.route_of(a)[0] and j.extra["to"] == net.route_of(a)[1]
        for s, nxt in zip(segs, segs[1:], strict=False):
            assert nxt.entry == s.exit_pose
        assert all(net.boundary.buffer(1e-3).contains(s.polygon) for s in segs)


@pytest.mark.slow
def test_two_avs_on_their_own_routes_reach_their_own_exits(tmp_path):
    path = tmp_path / "x.toml"
    path.write_text('steps = 400\n[network]\nkind = "crossroads"\nturn = "left"\n'
                    '[[av]]\nid = "av0"\ngoal = "exit"\n'
                    '[[av]]\nid = "av1"\ngoal = "exit"\nfrom = "EC"\nto = "CN"\n')  # fmt: skip
    r = cosim_run(tmp_path, path, "--controller", "aif")
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert all(a["reached"] for a in s["avs"]) and s["collisions"] == 0
    last = {}
    for row in (tmp_path / "out" / "trajectories.csv").read_text().splitlines()[1:]:
        f = row.split(",")
        if f[3] == "av":
            last[f[2]] = (float(f[4]), float(f[5]))
    # the last recorded pose: av0 beyond the west exit (x < 0), av1 beyond the north exit (y > 0)
    net = networks.resolve({"kind": "crossroads"}, "x.toml")
    west = net.graph.centre_line("CW").coords[0]
    north = net.graph.centre_line("CN").coords[0]
    assert last["av0"][0] < west[0] - 1.0 and abs(last["av0"][1] - west[1]) < 4.0
    assert last["av1"][1] > north[1] + 1.0 and abs(last["av1"][0] - north[0]) < 4.0


JUNCTION_TABLES = [{"kind": "crossroads", "turn": t} for t in ("left", "straight", "right")] + [
    {"kind": "t-junction", "turn": t} for t in ("left", "right")] + [{"kind": "roundabout"}, {"kind": "merge"}]


@pytest.mark.parametrize("table", JUNCTION_TABLES, ids=lambda t: "-".join(map(str, t.values())))
def test_junction_polygon_leaves_the_other_mouths_out(table):
    """The other approaches' mouths (where their vehicles wait and leave) are out of the AV's junction polygon,
    its own entry and exit mouths in: it is in its exit edge's band before it leaves the junction."""
    from networks.vtypes import AV_PARAMS

    net = networks.resolve(table, "x.toml")
    g, depth = net.graph, AV_PARAMS.length / 2
    for j in (s for s in net.segments if s.kind == "junction"):
        a, b = j.extra["from"], j.extra["to"]
        node = g.net.getEdge(a).getToNode()
        shape = g.junction_shape(a)
        for e, at_end in [(e, True) for e in node.getIncoming()] + [(e, False) for e in node.getOutgoing()]:
            if e.isSpecial():  # internal lanes
                continue
            mouth = g.mouth(e.getID(), at_end, depth).intersection(shape)
            if mouth.area < 1.0:
                continue
            share = j.polygon.intersection(mouth).area / mouth.area
            if e.getID() in (a, b):
                assert share > 0.99, (j.extra, e.getID(), share)
            else:  # the AV's own path band (as wide as its wider edge) may cover a part: a ramp runs alongside
                assert share < 0.35, (j.extra, e.getID(), share)
        assert j.polygon.geom_type == "Polygon" and j.polygon.is_valid


def test_spread_routes_take_other_approaches_and_movements():
    net = networks.resolve({"kind": "crossroads", "turn": "left"}, "x.toml")
    routes = net.graph.spread_routes(net.av_route, 3)
    assert routes[0] == ("SC", "CW")
    assert len({a for a, _ in routes}) == 3  # three approaches
    entries, exits = net.graph.fringe()
    assert all(a in entries and b in exits and net.graph.route(a, b) for a, b in routes)
    assert all(a[0] != b[1] for a, b in routes)  # no U-turn back to the own arm
    town = networks.resolve({"kind": "town", "size": 4}, "x.toml")
    t_routes = town.graph.spread_routes(town.av_route, 3)
    assert len({a for a, _ in t_routes}) == 3 and all(len(town.graph.route(a, b)) >= 2 for a, b in t_routes[1:])
