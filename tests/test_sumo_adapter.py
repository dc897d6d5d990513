import subprocess
import sys

import pytest

from cosim.core.errors import FatalError


def test_importing_the_adapter_starts_nothing():
    code = "import sys, cosim.sumo, cosim.run.session; print('libsumo' in sys.modules, 'traci' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]


def test_a_sumo_that_cannot_start_is_a_clear_error(tmp_path):
    from cosim.sumo import start

    with pytest.raises(FatalError) as e:
        start(["-n", str(tmp_path / "missing.net.xml")])
    assert "SUMO did not start" in str(e.value) and "missing.net.xml" in str(e.value)


def test_round_trip_of_a_placed_vehicle(tmp_path):
    """place() takes the ENU centre pose; vehicles() gives it back after SUMO's front-bumper frame."""
    import networks
    from cosim.sumo import start
    from networks.demand import write_routes

    net = networks.get("unmarked-road")
    routes = write_routes(tmp_path / "r.rou.xml", net, [], [], 1)
    with start([*net.build(tmp_path / "cache").sumo_args(), "-r", str(routes), "--step-length", "0.1"]) as sim:
        sim.step()
        sim.add_vehicle("av0", "av_route", "av", 5.0)
        sim.step()
        for k in range(5):
            sim.place("av0", 50.0 + k, -2.5, 0.1, 3.0, 4.5)
            sim.step()
        (v,) = [v for v in sim.vehicles() if v.id == "av0"]
        assert (v.x, v.y, v.h) == pytest.approx((54.0, -2.5, 0.1), abs=1e-6)
        assert (v.length, v.width) == (4.5, 1.8)


def test_columnar_world_equals_what_sumo_reports_per_vehicle(tmp_path):
    """world(): one row per vehicle, equal to SUMO's own per-vehicle getters converted by cosim.core.frames."""
    import math

    import networks
    from cosim.core.frames import sumo_to_centre
    from cosim.scenario import load
    from cosim.sumo import COLUMNS, start
    from networks.demand import write_routes

    scen = load("unmarked-road", networks.names())
    net = networks.get(scen.network)
    routes = write_routes(tmp_path / "r.rou.xml", net, scen.flows, [], 3)
    with start([*net.build(tmp_path / "cache").sumo_args(), "-r", str(routes), "--step-length", "0.1"]) as sim:
        for _ in range(300):
            sim.step()
        world, m = sim.world(), sim._m
        assert len(world) >= 5 and world.data.shape == (len(world), len(COLUMNS))
        assert sorted(world.ids) == sorted(m.vehicle.getIDList())
        for i, vid in enumerate(world.ids):
            vtype = m.vehicle.getTypeID(vid)
            length, width = m.vehicletype.getLength(vtype), m.vehicletype.getWidth(vtype)
            x, y, h = sumo_to_centre(*m.vehicle.getPosition(vid), m.vehicle.getAngle(vid), length)
            v = m.vehicle.getSpeed(vid)
            expected = [x, y, h, v, m.vehicle.getAcceleration(vid), length, width, v * math.cos(h), v * math.sin(h)]
            assert world.types[i] == vtype and world.data[i].tolist() == expected
        records = sim.vehicles()
        assert [r.id for r in records] == list(world.ids)
        assert [[r.x, r.y, r.h, r.speed, r.accel, r.length, r.width] for r in records] == world.data[:, :7].tolist()
        sub = world.take([2, 0])
        assert sub.ids == (world.ids[2], world.ids[0]) and sub.data.tolist() == world.data[[2, 0]].tolist()


def _askew_av_and_a_human_from_behind(tmp_path, monkeypatch, fix: bool):
    """An AV standing at 40° to the 6 m wide lane of unmarked-road, a car coming from behind 1.5 m right of
    the lane's centre: clear of an aligned AV's box, into the rotated body. Returns (the car's speed at its
    closest, the largest footprint overlap [m²], the AV as world() reports it, its lateral position and
    width in SUMO, and SUMO's width and length of it once released to SUMO's driver)."""
    import math

    import networks
    from cosim import sumo as adapter
    from networks.demand import write_routes
    from networks.geometry import vehicle_polygon

    net = networks.get("unmarked-road")
    routes = write_routes(tmp_path / "r.rou.xml", net, [], [], 1)
    if not fix:  # SUMO always gets the AV's own box at its front bumper
        monkeypatch.setattr(adapter, "ASKEW_TOL", math.inf)
    with adapter.start([*net.build(tmp_path / "cache").sumo_args(), "-r", str(routes), "--step-length",
                        "0.1", "--collision.action", "warn"]) as sim:
        m = sim._m
        sim.step()
        sim.add_vehicle("av0", "av_route", "av", 50.0)
        m.vehicle.add("h0", "av_route", typeID="car", depart="now", departPos="5", departSpeed="8")
        sim.step()
        m.vehicle.moveToXY("h0", "", -1, 20.0, -4.5, 90.0, keepRoute=2)  # lane centre y = -3
        m.vehicle.setLaneChangeMode("h0", 0)
        overlap, speeds = 0.0, []
        for _ in range(120):
            sim.place("av0", 60.0, -3.0, math.radians(40.0), 0.0, 4.5)
            sim.step()
            w = {v.id: v for v in sim.vehicles()}
            a, h = w["av0"], w["h0"]
            pa = vehicle_polygon(a.x, a.y, a.h, a.length, a.width)
            ph = vehicle_polygon(h.x, h.y, h.h, h.length, h.width)
            overlap = max(overlap, pa.intersection(ph).area)
            speeds.append((pa.distance(ph), h.speed))
        lat, width = m.vehicle.getLateralLanePosition("av0"), m.vehicle.getWidth("av0")
        sim.release("av0")
        return min(speeds)[1], overlap, a, lat, (width, m.vehicle.getWidth("av0"), m.vehicle.getLength("av0"))


@pytest.mark.slow
def test_humans_drive_into_an_askew_av_that_sumo_sees_as_its_own_box(tmp_path, monkeypatch):
    """Without the lane-frame extent SUMO boxes the AV at its front bumper (1.45 m left): the car passes through."""
    speed, overlap, _, lat, _ = _askew_av_and_a_human_from_behind(tmp_path, monkeypatch, fix=False)
    assert lat == pytest.approx(0.5 * 4.5 * 0.6428, abs=0.01)
    assert overlap > 1.0 and speed > 10.0


@pytest.mark.slow
def test_humans_stop_behind_an_askew_av_given_its_lane_frame_extent(tmp_path, monkeypatch):
    """place() gives SUMO the rotated footprint's extent around its centre: the car brakes and stays clear."""
    speed, overlap, av, lat, sizes = _askew_av_and_a_human_from_behind(tmp_path, monkeypatch, fix=True)
    assert lat == pytest.approx(0.0, abs=0.01)
    assert overlap == 0.0 and speed < 0.1
    assert (av.x, av.y, av.h, av.length, av.width) == pytest.approx((60.0, -3.0, 0.6981317, 4.5, 1.8))
    assert av.type == "av"  # world() reports the AV's own type and size, not SUMO's copy of the extent
    assert sizes == pytest.approx((4.5 * 0.6428 + 1.8 * 0.7660, 1.8, 4.5), abs=0.01)  # own size once SUMO drives


@pytest.mark.slow
def test_sumo_collisions_with_an_askew_av_count_only_where_the_footprints_touch(tmp_path):
    """SUMO's box of an askew AV is larger than its footprint: a bicycle in the box's empty corner is a
    SUMO collision that collisions() drops; one on the AV's body stays."""
    import math

    import networks
    from cosim.sumo import start
    from networks.demand import write_routes
    from networks.geometry import vehicle_polygon

    net = networks.get("unmarked-road")
    routes = write_routes(tmp_path / "r.rou.xml", net, [], [], 1)
    found = {}
    for y_bike in (-5.3, -4.3):  # beside the AV's rear edge, 0.17 m clear; on its rear corner
        with start([*net.build(tmp_path / "cache").sumo_args(), "-r", str(routes), "--step-length", "0.1",
                    "--collision.action", "warn"]) as sim:
            sim.step()
            sim.add_vehicle("av0", "av_route", "av", 50.0)
            sim.add_vehicle("b0", "av_route", "bicycle", 20.0)
            sim.step()
            sim.step()
            for _ in range(3):
                sim.place("av0", 60.0, -3.0, math.radians(40.0), 0.0, 4.5)
                sim.place("b0", 57.6, y_bike, 0.0, 0.0, 1.8)
                sim.step()
            w = {v.id: vehicle_polygon(v.x, v.y, v.h, v.length, v.width) for v in sim.vehicles()}
            raw = {(c.collider, c.victim) for c in sim._m.simulation.getCollisions()}
            found[y_bike] = (raw, {(c.collider, c.victim) for c in sim.collisions()}, w["av0"].distance(w["b0"]))
    assert found[-5.3] == ({("b0", "av0")}, set(), pytest.approx(0.169, abs=0.01))
    assert found[-4.3][0] == found[-4.3][1] == {("b0", "av0")} and found[-4.3][2] == 0.0
