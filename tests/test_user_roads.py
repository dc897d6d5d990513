"""The users' roads study (studies/user-roads.toml): each scenario variant parses, builds and runs."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib

import networks
from cosim import scenario
from cosim.core.dynamics import VehicleParams
from cosim.study import spec
from networks.segmenter import LATERAL_MARGIN

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "studies" / "user-roads.toml"
BUILTIN_CURVE_RADIUS = 80.0
"""Radius of the built-in ``unmarked-curve``'s bends [m]."""


def variants(tmp_path: Path) -> dict[str, Path]:
    """Write each aif cell's scenario variant as the study runs it; name → file."""
    st = spec.load(STUDY)
    out = {}
    for cell in st.cells():
        if cell.controller == "aif":
            p = tmp_path / f"{cell.variant}.toml"
            p.write_text(spec.derived_scenario(cell, str(STUDY)))
            out[cell.scenario] = p
    return out


def test_the_study_has_four_user_roads_with_aif_and_the_sumo_baseline():
    st = spec.load(STUDY)
    assert set(st.controllers) == {"aif", "sumo"}
    assert len(st.scenarios) == 4 and len(st.cells()) == 8
    for s in st.scenarios:
        raw = tomllib.loads(st.files[s].read_text())
        assert raw["network"]["kind"] == "road", s  # a [network] table, not a built-in name


def test_each_user_road_parses_and_builds_with_netconvert(tmp_path):
    car = VehicleParams()
    files = variants(tmp_path)
    nets = {}
    for name, path in files.items():
        scen = scenario.load(path, networks.names())
        assert isinstance(scen.network, dict) and scen.network["kind"] == "road"
        net = networks.resolve(scen.network, scen.source)
        built = net.build(tmp_path / "cache")
        assert built.net_file.is_file() and built.net_file.stat().st_size > 0
        assert "east" in net.flows_from_to
        for a, b in zip(net.segments, net.segments[1:], strict=False):
            assert a.exit_pose == b.entry
        nets[name] = (scen, net)
    layouts = {n: s.network.get("layout", "two-lane") for n, (s, _) in nets.items()}
    assert "shared" in layouts.values()
    assert all("west" in net.flows_from_to for _, net in nets.values())  # oncoming traffic everywhere
    bands = {n: min(seg.exit_width for seg in net.segments) for n, (_, net) in nets.items()}
    narrowest = car.width + 2 * LATERAL_MARGIN
    assert min(bands.values()) == pytest.approx(narrowest)  # as narrow as the validation allows
    assert max(bands.values()) > 6.0  # wider than the built-ins' 6 m lane
    radii = [1 / abs(k) for s, _ in nets.values() for _, k in s.network["pieces"] if k]
    assert min(radii) < BUILTIN_CURVE_RADIUS / 1.5
    types = {f.type for s, _ in nets.values() for f in s.flows}
    assert {"car", "truck", "motorcycle", "bicycle"} <= types


@pytest.mark.slow
@pytest.mark.parametrize("name", ["user-s-curve", "user-shared", "user-narrow", "user-wide"])
def test_each_user_road_runs_with_libsumo(tmp_path, name):
    path = variants(tmp_path)[name]
    out = tmp_path / "out"
    r = subprocess.run(
        [sys.executable, "-m", "cosim", "run", str(path), "--controller", "sumo", "--seed", "1", "--steps", "150",
         "--no-plot", "--out", str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == 150 and s["fallback_steps"] == 0
    assert s["segments_total"] == len(networks.resolve(tomllib.loads(path.read_text())["network"], str(path)).segments)
    assert s["segments_completed"] >= 1 and math.isfinite(s["av_speed_mps"]) and s["av_speed_mps"] > 1.0


def _aif_run(tmp_path: Path, road: str, seed: int) -> tuple[dict, list[dict]]:
    """200 steps of ``studies/roads/ROAD.toml`` with the AIF: its summary and events."""
    out = tmp_path / "out"
    r = subprocess.run(
        [sys.executable, "-m", "cosim", "run", str(ROOT / "studies" / "roads" / f"{road}.toml"), "--controller",
         "aif", "--seed", str(seed), "--steps", "200", "--deadline-ms", "2000", "--no-plot", "--out", str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines() if x.strip()]
    return json.loads((out / "summary.json").read_text()), events


@pytest.mark.slow
def test_aif_drives_the_narrow_road_at_cruise_speed(tmp_path):
    """On user-narrow (0.3 m to spare each side) the AIF, alone ahead of the traffic, cruises: the lane's
    edges shrink its clearance by its closed-loop spread, which does not grow with speed."""
    s, _ = _aif_run(tmp_path, "user-narrow", 1)
    assert s["collisions"] == 0 and s["sumo_collisions"] == 0 and s["fallback_steps"] == 0, s
    assert s["av_speed_mps"] > 11.0, s  # the slowest cruise candidate is 3.5 m/s, SUMO's driver 13.2 m/s
    assert s["min_lateral_clearance_m"] > 0.1, s


def test_a_footprint_crossing_a_slanted_road_end_touches_no_boundary():
    from cosim.scenario import drivable
    from networks.geometry import vehicle_polygon

    path = ROOT / "studies" / "roads" / "user-wide.toml"
    net = networks.resolve(tomllib.loads(path.read_text())["network"], str(path))
    end = net.segments[-1].exit_pose
    assert abs(math.sin(end.h)) > 0.1  # the road ends at a slant
    area = drivable(net)
    car = VehicleParams()
    c, s = math.cos(end.h), math.sin(end.h)
    for ahead in (-3.0, -1.0, 0.0, 1.0, 3.0):  # the AV's centre that far past the exit, in its lane's middle
        fp = vehicle_polygon(end.x + ahead * c, end.y + ahead * s, end.h, car.length, car.width)
        assert area.contains(fp), ahead
    off = vehicle_polygon(end.x - 10 * c + 8 * s, end.y - 10 * s - 8 * c, end.h, car.length, car.width)
    assert not area.contains(off)  # beside the lane before the end: outside


@pytest.mark.slow
def test_on_a_road_without_junctions_the_aif_never_gives_way(tmp_path):
    """user-s-curve (40 m bends), seed 10: an oncoming truck rides the centre line through the second bend.
    Held straight, its ray crosses the AV's side of the road; no junction follows, so the gate never
    stops the AV for it (``Place.junction_ahead``), and the AV passes it with room to spare."""
    s, events = _aif_run(tmp_path, "user-s-curve", 10)
    assert not [e for e in events if e.get("detail", {}).get("kind") == "give_way"]
    assert s["collisions"] == 0 and s["min_lateral_clearance_m"] > 0.5, s
