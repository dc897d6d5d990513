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
