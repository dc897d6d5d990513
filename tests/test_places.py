"""Places described in a scenario file: [network] tables of kind lot and road (parse, build, run, bad input)."""

import json
import math
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import networks
from cosim import scenario
from cosim.core.errors import UserError

LOT = """
name = "my-lot"
steps = 30
[network]
kind = "lot"
rows = {rows}
spots_per_row = 4
spot_width = 2.6
spot_length = 5.0
aisle_width = 7.0
margin = 6.0
[[av]]
id = "av0"
goal = "B1"
[[parked]]
spot = "B0"
"""

ROAD = """
name = "my-road"
steps = 30
[network]
kind = "road"
pieces = [[200.0, 0.0], [125.0, 0.008], [200.0, 0.0]]
layout = "{layout}"
width = 12.0
segment_length = 50.0
[[av]]
id = "av0"
goal = "exit"
[[flow]]
type = "car"
route = "east"
vehs_per_hour = 600
"""


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_lot_table_builds_rows_and_names(tmp_path):
    for rows in (1, 2):
        scen = scenario.load(write(tmp_path, LOT.format(rows=rows)), networks.names())
        assert isinstance(scen.network, dict)
        net = networks.resolve(scen.network, scen.source)
        ids = [s.id for s in net.lot.spots]
        assert ids == [f"B{i}" for i in range(4)] + ([f"T{i}" for i in range(4)] if rows == 2 else [])
        assert all(s.width == 2.6 and s.depth == 5.0 for s in net.lot.spots)
        minx, miny, maxx, maxy = net.boundary.bounds
        assert (maxx - minx, maxy - miny) == pytest.approx((2 * 6.0 + 4 * 2.6, rows * 5.0 + 7.0))
        built = net.build(tmp_path / "cache")
        assert built.net_file.is_file()


def test_table_networks_get_their_own_cache_key(tmp_path):
    cache = tmp_path / "cache"
    t1 = {"kind": "lot", "spots_per_row": 3, "spot_width": 3.0, "spot_length": 5.5, "aisle_width": 8.0}
    t2 = {**t1, "spot_width": 2.6}
    a, b = (networks.resolve(t, str(tmp_path / "x.toml")).build(cache) for t in (t1, t2))
    builtin = networks.get("parking-6x4").build(cache)
    assert len({a.net_file.parent, b.net_file.parent, builtin.net_file.parent}) == 3
    again = networks.resolve(dict(t1), str(tmp_path / "x.toml")).build(cache)
    assert again.net_file == a.net_file  # same source, same key: reused


@pytest.mark.parametrize("layout", ["two-lane", "shared", "one-way"])
def test_road_table_builds_east_and_west(tmp_path, layout):
    scen = scenario.load(write(tmp_path, ROAD.format(layout=layout)), networks.names())
    net = networks.resolve(scen.network, scen.source)
    assert net.kind == "road"
    assert net.reference_line.length == pytest.approx(525.0, abs=0.5)
    assert len(net.segments) == math.ceil(525.0 / 50.0 - 1e-9) - (525 % 50 < 4.5)
    assert ("west" in net.flows_from_to) == (layout != "one-way")
    band = net.segments[0].exit_width
    assert band == pytest.approx(6.0 if layout != "one-way" else 12.0)
    for a, b in zip(net.segments, net.segments[1:], strict=False):
        assert a.exit_pose == b.entry
    net.build(tmp_path / "cache")


def cosim_run(tmp_path, path, *extra):
    return subprocess.run(
        [sys.executable, "-m", "cosim", "run", str(path), "--controller", "reference", "--out",
         str(tmp_path / "out"), *extra],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip


ANGLED = LOT.format(rows=2).replace("margin = 6.0", "margin = 6.0\nspot_angle = 60")


@pytest.mark.slow
@pytest.mark.parametrize("text", [LOT.format(rows=1), ANGLED, ROAD.format(layout="shared")],
                         ids=["lot", "angled-lot", "road"])  # fmt: skip
def test_table_scenario_runs(tmp_path, text):
    r = cosim_run(tmp_path, write(tmp_path, text), "--steps", "20")
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["steps"] == 20 and s["fallback_steps"] == 0
    cfg = json.loads((tmp_path / "out" / "config.json").read_text())
    assert isinstance(cfg["scenario"]["network"], dict)
    assert cfg["scenario"]["network"]["kind"] in ("lot", "road")


BAD = [
    (LOT.format(rows=2).replace("spot_width = 2.6", "spot_width = 1.2"), "network.spot_width", "1.2"),
    (LOT.format(rows=2).replace("spot_length = 5.0", "spot_length = 3.0"), "network.spot_length", "3.0"),
    (LOT.format(rows=2).replace("spots_per_row = 4", "spots_per_row = 0"), "network.spots_per_row", "0"),
    (LOT.format(rows=3), "network.rows", "3"),
    (LOT.format(rows=2).replace("margin = 6.0", "margin = -1.0"), "network.margin", "-1.0"),
    (LOT.format(rows=2).replace("margin = 6.0", "margin = 6.0\nspot_colour = 1"), "network.spot_colour", ""),
    (LOT.format(rows=2).replace("margin = 6.0", "margin = 6.0\nspot_angle = 30"), "network.spot_angle", "30"),
    (ROAD.format(layout="two-lane").replace("[200.0, 0.0], [125", "[-200.0, 0.0], [125"), "network.pieces[0]", ""),
    (ROAD.format(layout="two-lane").replace("0.008", "0.2"), "network.pieces[1]", "0.2"),
    (ROAD.format(layout="zigzag"), "network.layout", "zigzag"),
    (ROAD.format(layout="two-lane").replace('kind = "road"', 'kind = "maze"'), "network.kind", "maze"),
    (ROAD.format(layout="two-lane").replace("width = 12.0", "width = 3.0"), "network.width", "3.0"),
    (ROAD.format(layout="two-lane").replace("segment_length = 50.0", "segment_length = 2.0"),
     "network.segment_length", "2.0"),
    (ROAD.format(layout="two-lane").replace('route = "east"', 'route = "north"'), "flow[0].route", "north"),
]


@pytest.mark.parametrize(("text", "field", "value"), BAD, ids=[b[1] + "=" + b[2] for b in BAD])
def test_bad_place_input_is_one_line_exit_2(tmp_path, text, field, value):
    path = write(tmp_path, text)
    r = cosim_run(tmp_path, path, "--steps", "5")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert str(path) in lines[0] and f"'{field}'" in lines[0] and value in lines[0]
    assert "Traceback" not in r.stderr


def test_resolve_refuses_non_tables():
    with pytest.raises(UserError, match="expected one of"):
        networks.resolve("parking-99", "x.toml")
    with pytest.raises(UserError, match="expected a built-in name or a table"):
        networks.resolve(3, "x.toml")


@pytest.mark.parametrize("angle", [60, 45])
def test_angled_lot_spots_tile_inside_the_lot(tmp_path, angle):
    table = {"kind": "lot", "rows": 2, "spots_per_row": 5, "spot_width": 2.6, "spot_length": 5.0,
             "aisle_width": 6.0, "margin": 4.0, "spot_angle": angle}  # fmt: skip
    net = networks.resolve(table, str(tmp_path / "a.toml"))
    polys = [s.polygon() for s in net.lot.spots]
    assert all(net.boundary.contains(p) for p in polys)
    assert all(a.intersection(b).area < 1e-6 for i, a in enumerate(polys) for b in polys[i + 1 :])
    lot = net.lot
    for s in lot.spots:  # each row reaches the aisle's edge, its axis at the angle to the aisle
        _, miny, _, maxy = s.polygon().bounds
        edge = lot.aisle_y - lot.aisle_width / 2 if s.id[0] == "B" else lot.aisle_y + lot.aisle_width / 2
        assert (maxy if s.id[0] == "B" else miny) == pytest.approx(edge)
        assert math.degrees(abs(s.h)) == pytest.approx(angle)
    net.build(tmp_path / "cache")


LOT_TABLE = {"kind": "lot", "rows": 2, "spots_per_row": 3, "spot_width": 2.6, "spot_length": 5.0,
             "aisle_width": 7.0, "margin": 6.0, "spot_angle": 60}  # fmt: skip
ROAD_TABLE = {"kind": "road", "pieces": [[100.0, 0.0], [50.0, 0.01]], "layout": "shared", "width": 9.0,
              "segment_length": 40.0, "edge_length": 50.0}  # fmt: skip
LEAF = (st.booleans() | st.integers(-10, 1000) | st.floats(allow_nan=True, allow_infinity=True)
        | st.sampled_from(["", "lot", "road", "two-lane", "x" * 300]) | st.lists(st.floats(-1, 500), max_size=3)
        | st.lists(st.lists(st.floats(-1.0, 300.0), max_size=3), max_size=3))  # fmt: skip


@settings(max_examples=150, deadline=None)
@given(st.sampled_from([LOT_TABLE, ROAD_TABLE]), st.dictionaries(st.sampled_from(
    sorted(set(LOT_TABLE) | set(ROAD_TABLE) | {"name", "typo"})), LEAF, max_size=3))
def test_any_table_builds_or_is_a_user_error(base, changes):
    try:
        net = networks.resolve({**base, **changes}, "f.toml")
    except UserError as e:
        assert str(e).startswith("f.toml: ") and "\n" not in str(e)
        return
    assert net.boundary.is_valid and net.boundary.area > 0


@pytest.mark.slow
def test_the_aif_runs_its_predictor_resampled_at_0_2_s_and_refuses_0_25_s(tmp_path):
    # real processes: the controller wraps the 0.1 s predictor at 0.2 s; at 0.25 s it stops with one line
    for dt, ok in ((0.2, True), (0.25, False)):
        text = LOT.format(rows=1).replace("steps = 30", f"steps = 10\nstep_length = {dt}")
        out = tmp_path / f"out-{dt}"
        r = subprocess.run([sys.executable, "-m", "cosim", "run", str(write(tmp_path, text, f"s{dt}.toml")),
                            "--controller", "aif", "--deadline-ms", "3000", "--out", str(out)],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
        lost = [e for e in events if e["event"] == "controller_lost"]
        if ok:
            s = json.loads((out / "summary.json").read_text())
            assert not lost and s["avs"][0]["fallback_steps"] == 0, r.stderr
        else:
            assert lost, r.stderr
            log = (out / "controller-av0.log").read_text()
            lines = [ln for ln in log.splitlines() if "not an integer multiple" in ln]
            assert len(lines) == 1 and "0.1 s" in lines[0] and "0.25 s" in lines[0], log
            assert "Traceback" not in log
