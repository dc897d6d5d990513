import subprocess
import sys

import pytest

from cosim.errors import FatalError


def test_importing_the_adapter_starts_nothing():
    code = "import sys, cosim.sumo, cosim.orchestrator; print('libsumo' in sys.modules, 'traci' in sys.modules)"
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
