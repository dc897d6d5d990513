"""The pieces of cosim.run alone: the live bus source's checks on real zenoh, the recorded source's order,
observation building and goal checks on a real network, each built through its constructor."""

import time

import numpy as np
import pytest

import networks
from cosim.core import bus as busmod
from cosim.core.bus import SCHEMA_VERSION, BusConfig, Command, Observation, decode, encode
from cosim.core.dynamics import make_state
from cosim.recorder import Recorder, read_bus_log
from cosim.run.area import Area
from cosim.run.commands import LiveBus, Recorded, SumoDriver
from cosim.run.goals import Goals
from cosim.run.observe import REACH, Observer, vehicle_spec
from cosim.run.vehicles import AV
from cosim.run.world import WorldView
from cosim.scenario import load
from cosim.sumo import COLUMNS, World


def command(run="r1", step=3, av="av0", throttle=0.5, steer=0.0, token="", **kw):
    return encode(Command(SCHEMA_VERSION, run, step, 0.3, av, throttle, steer, token=token, **kw))


@pytest.fixture
def live(tmp_path):
    """A LiveBus listening on loopback, a second session that plays the controllers, and the recorder."""
    from contextlib import ExitStack

    import zenoh

    scen = load("parking-6x4", networks.names())
    port = busmod.free_tcp_port()
    with ExitStack() as stack:
        rec = stack.enter_context(Recorder(tmp_path / "run"))
        params = {"av0": scen.vehicle, "av1": scen.vehicle}
        src = LiveBus.open(stack, BusConfig(listen=(f"tcp/127.0.0.1:{port}",)), "r1", params,
                           {"av0": "t0", "av1": "t1"}, rec, 2000.0, 0.1)
        peer = stack.enter_context(zenoh.open(busmod.zenoh_config(BusConfig(connect=(f"tcp/127.0.0.1:{port}",)))))
        for av in ("av0", "av1"):
            token = peer.liveliness().declare_token(busmod.key_alive("r1", av))
            stack.callback(token.undeclare)
        t0 = time.monotonic()
        while len(src.alive) < 2 and time.monotonic() - t0 < 10:
            time.sleep(0.01)
        assert src.alive == {"av0", "av1"}
        yield src, peer, rec, tmp_path / "run"


def test_live_bus_applies_one_good_command_and_counts_every_bad_one(live):
    src, peer, rec, out = live
    pub = peer.declare_publisher(busmod.key_cmd("r1", "av0"))
    hostile = [
        (b"\x93garbage", "malformed"),
        (command(token="wrong"), "bad_token"),
        (command(av="av1", token="t1"), "wrong_run_or_av"),  # on av0's key
        (command(run="other", token="t0"), "wrong_run_or_av"),
        (command(throttle=1e3, token="t0"), "out_of_range"),
        (command(token="t0", events=("x",) * 40), "oversized"),
    ]
    for payload, _ in hostile:
        pub.put(payload)
    pub.put(command(step=2, token="t0"))  # another step: dropped
    pub.put(command(token="t0", throttle=0.25))
    pub.put(command(token="t0", throttle=0.75))  # a second one for the same step
    peer.put(busmod.key_cmd("r1", "av1"), command(av="av1", token="t1", throttle=-0.5))
    time.sleep(0.3)  # all in the subscriber's queue before collect reads it
    got = src.collect(3, ["av0", "av1", "av2"], time.perf_counter())  # av2 has no live controller: not waited for
    assert sorted(got) == ["av0", "av1"] and got["av0"].throttle == 0.25 and got["av1"].throttle == -0.5
    reasons = sorted([r for _, r in hostile] + ["duplicate"])
    assert sum(src.rejected.values()) == len(reasons) and src.dropped == 1 and len(src.rtt_ms) == 2
    assert src.missing("av0") == "deadline" and src.missing("av2") == "no_controller"
    rec.step_text("")  # flushes bus.log
    kinds = [(kind, note) for kind, _, _, _, note, _ in read_bus_log(out / "bus.log")]
    assert kinds.count(("cmd", "")) == 2 and kinds.count(("dropped", "")) == 1
    assert sorted(n for k, n in kinds if k == "rejected") == reasons


def test_recorded_source_replays_each_step_in_recorded_order(tmp_path):
    payloads = {4: [command(step=4, av="av1", throttle=-1.0), command(step=4, av="av0", throttle=1.0)],
                5: [command(step=5, av="av0", throttle=0.1)]}
    with Recorder(tmp_path / "r") as rec:
        src = Recorded(payloads, rec)
        assert src.collect(3, ["av0"], 0.0) == {}
        got = src.collect(4, ["av0", "av1"], 0.0)
        assert list(got) == ["av1", "av0"] and got["av0"].throttle == 1.0
        assert src.missing("av0") == "no_controller"
        rec.step_text("")
    logged = [(k, s, av) for k, s, _, av, _, _ in read_bus_log(tmp_path / "r" / "bus.log")]
    assert logged == [("cmd", 4, "av1"), ("cmd", 4, "av0")]
    assert SumoDriver().collect(4, ["av0"], 0.0) == {} and SumoDriver().missing("av0") is None


class Sim:
    """SUMO's world after a step, as the adapter hands it over (pure: the observer reads no more)."""

    def __init__(self, world):
        self._world = world

    def time(self):
        return 1.5

    def world(self):
        return self._world


def test_observation_holds_the_ego_goal_boundary_and_only_vehicles_in_reach(tmp_path):
    scen = load("parking-6x4", networks.names())
    net = networks.get(scen.network)
    spot = net.lot.spot(scen.avs[0].goal)
    avs = {"av0": AV.at("av0", spot.id, np.array([5.0, net.lot.aisle_y, 1.0, 0.0, 0.0]), scen.vehicle),
           "av1": AV.at("av1", scen.avs[1].goal, np.array([9.0, net.lot.aisle_y, 0.0, 0.0, 0.0]), scen.vehicle)}
    avs["av1"].link.plan, avs["av1"].link.plan_dt = ((10.0, net.lot.aisle_y, 0.0),), 0.1
    data = np.zeros((3, len(COLUMNS)))
    data[:, 0] = [8.0, 5.0 + REACH + 1.0, 5.0]  # near, out of reach, near
    data[:, 1] = net.lot.aisle_y
    data[:, 5], data[:, 6] = 4.5, 1.8
    sumo_world = World(("h0", "far", "parked_B0", "av0", "av1")[:3], ("car",) * 3, data)
    with Recorder(tmp_path / "r") as rec:
        goals = Goals(net, rec, 0.1)
        view = WorldView(Sim(sumo_world), avs, {"parked_B0"}, goals)
        view.read(0)
        view.in_sumo = {"av0", "av1"}  # SUMO has both AVs: their rows are not in this made-up world
        obs = Observer(net, Area(net), goals, vehicle_spec(scen.vehicle), "r1", 0.1).build(avs["av0"], 7, view, avs)
    obs = decode(encode(obs), Observation)
    assert (obs.run, obs.step, obs.t, obs.av, obs.goal_kind) == ("r1", 7, 1.5, "av0", "spot")
    assert obs.goal == (spot.x, spot.y, spot.h) and obs.ego == (5.0, net.lot.aisle_y, 1.0, 0.0, 0.0)
    assert [(o.id, o.kind) for o in obs.others] == [("h0", "human"), ("parked_B0", "parked"), ("av1", "av")]
    assert obs.others[-1].plan == avs["av1"].link.plan
    assert len(obs.boundary) >= 4 and view.humans_seen == {"h0", "far"}


def test_goal_check_parks_an_av_only_at_its_spot_and_slow(tmp_path):
    scen = load("parking-6x4", networks.names())
    net = networks.get(scen.network)
    spot = net.lot.spot(scen.avs[0].goal)
    with Recorder(tmp_path / "r") as rec:
        goals = Goals(net, rec, 0.1)
        fast = AV.at("av0", spot.id, np.array(make_state(spot.x, spot.y, 2.0, spot.h)), scen.vehicle)
        goals.check(fast, 10, 1.0)
        still = AV.at("av0", spot.id, np.array(make_state(spot.x + 0.1, spot.y, 0.2, spot.h + np.pi)), scen.vehicle)
        goals.check(still, 12, 1.2)
    assert not fast.reached and still.reached and still.time_to_goal == 1.2


def test_demand_backlog_is_recorded_and_told_once_per_flow(tmp_path):
    from cosim.run.metrics import Backlog

    told = []
    with Recorder(tmp_path / "r") as rec:
        backlog = Backlog(rec, told.append)
        pending = [f"flow0_car_east.{i}" for i in range(8)] + ["flow1_car_west.0"]
        backlog.check(50, 5.0, pending)
        backlog.check(100, 10.0, pending + ["flow0_car_east.9"])
    lines = (tmp_path / "r" / "events.jsonl").read_text().splitlines()
    assert len(told) == 1 and "flow0_car_east" in told[0] and "8 vehicles" in told[0]
    assert len(lines) == 1 and '"demand_backlog"' in lines[0] and '"pending": 8' in lines[0]


def test_strict_json_never_writes_nan(tmp_path):
    import json

    from cosim.recorder import strict_json, write_json_atomic

    write_json_atomic(tmp_path / "x.json", {"a": float("nan"), "b": [1.0, float("inf")], "c": np.float64(2.5)})
    text = (tmp_path / "x.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": [1.0, None], "c": 2.5}
    assert strict_json({"k": 1}) == '{"k": 1}'
