import math
import time

import msgspec
import pytest
import zenoh
from conftest import spawn_controller, wait_alive

from cosim.core import bus
from cosim.core.errors import BadMessage

SPEC = bus.VehicleSpec(4.5, 1.8, 2.7, 5.0, 0.78, 15.0, 5.0)


def make_obs(**kw):
    base = dict(version=bus.SCHEMA_VERSION, run="r1", step=3, t=0.3, dt=0.1, av="av0",
                ego=(1.0, 2.0, 0.5, 0.0, 0.0), goal=(10.0, 2.0, 0.0), goal_kind="spot",
                boundary=((0.0, 0.0), (20.0, 0.0), (20.0, 10.0), (0.0, 10.0)),
                others=(bus.Vehicle("h1", "human", 5.0, 8.0, 1.0, 0.0, 0.0, 4.5, 1.8),), vehicle=SPEC, segment=0)
    base.update(kw)
    return bus.Observation(**base)


def make_cmd(**kw):
    base = dict(version=bus.SCHEMA_VERSION, run="r1", step=3, t=0.3, av="av0", throttle=0.5, steer=-0.1,
                compute_ms=0.2, token="")
    base.update(kw)
    return bus.Command(**base)


def test_round_trip_observation():
    m = make_obs()
    assert bus.decode(bus.encode(m), bus.Observation) == m


def test_round_trip_command():
    m = make_cmd()
    assert bus.decode(bus.encode(m), bus.Command) == m


@pytest.mark.parametrize("field", ["t", "throttle", "steer", "compute_ms"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_command_rejects_non_finite(field, bad):
    with pytest.raises(BadMessage) as e:
        bus.decode(bus.encode(make_cmd(**{field: bad})), bus.Command)
    assert e.value.reason == "non_finite"


@pytest.mark.parametrize("kw", [
    {"ego": (math.nan, 0.0, 0.0, 0.0, 0.0)}, {"goal": (0.0, math.inf, 0.0)}, {"t": math.nan}, {"dt": math.inf},
    {"boundary": ((0.0, math.nan), (1.0, 1.0), (0.0, 1.0))},
    {"others": (bus.Vehicle("h", "human", 0.0, 0.0, math.nan, 0.0, 0.0, 4.0, 2.0),)},
])
def test_observation_rejects_non_finite(kw):
    with pytest.raises(BadMessage) as e:
        bus.decode(bus.encode(make_obs(**kw)), bus.Observation)
    assert e.value.reason == "non_finite"


PLACE = bus.Place(spot=((8.5, 0.0), (11.5, 0.0), (11.5, 5.5), (8.5, 5.5)), mouth=((11.5, 5.5), (8.5, 5.5)),
                  aisle_width=8.0, aisle=((0.0, 5.5), (20.0, 5.5), (20.0, 13.5), (0.0, 13.5)),
                  obstacles=(((3.0, 3.0), (4.0, 3.0), (4.0, 4.0)),), direction="reverse",
                  ends=((0.0, 9.5, 0.0), (20.0, 9.5, 0.0)), junction_ahead=-1.0)


def test_place_round_trips_and_defaults_to_either():
    m = make_obs(place=PLACE)
    assert bus.decode(bus.encode(m), bus.Observation) == m
    assert make_obs().place.direction == "either"


@pytest.mark.parametrize("place, reason", [
    (bus.Place(direction="sideways"), "malformed"),
    (bus.Place(mouth=((0.0, 0.0),)), "malformed"),
    (bus.Place(aisle_width=math.nan), "non_finite"),
    (bus.Place(obstacles=(((0.0, math.inf), (1.0, 0.0), (1.0, 1.0)),)), "non_finite"),
    (bus.Place(ends=((0.0, 0.0, 0.0),)), "malformed"),
    (bus.Place(ends=((0.0, 0.0, 0.0), (1.0, math.nan, 0.0))), "non_finite"),
    (bus.Place(junction_ahead=math.inf), "non_finite"),
])
def test_bad_places_are_rejected(place, reason):
    with pytest.raises(BadMessage) as e:
        bus.decode(bus.encode(make_obs(place=place)), bus.Observation)
    assert e.value.reason == reason


PLAN = ((1.2, 2.0, 0.0), (1.4, 2.0, 0.05))


def test_plans_round_trip_and_are_optional():
    c = make_cmd(plan=PLAN, plan_dt=0.2)
    assert bus.decode(bus.encode(c), bus.Command) == c
    v = bus.Vehicle("av1", "av", 5.0, 8.0, 1.0, 0.0, 0.0, 4.5, 1.8, PLAN, 0.4, 0.2)
    m = make_obs(others=(v, bus.Vehicle("h1", "human", 5.0, 8.0, 1.0, 0.0, 0.0, 4.5, 1.8)))
    assert bus.decode(bus.encode(m), bus.Observation) == m


@pytest.mark.parametrize("kw, reason", [
    ({"plan": PLAN, "plan_dt": 0.0}, "malformed"),
    ({"plan": PLAN * 40, "plan_dt": 0.2}, "malformed"),
    ({"plan": ((1.0, math.nan, 0.0),), "plan_dt": 0.2}, "non_finite"),
    ({"plan": PLAN, "plan_dt": math.inf}, "non_finite"),
])
def test_bad_plans_are_rejected(kw, reason):
    with pytest.raises(BadMessage) as e:
        bus.decode(bus.encode(make_cmd(**kw)), bus.Command)
    assert e.value.reason == reason
    v = bus.Vehicle("av1", "av", 5.0, 8.0, 1.0, 0.0, 0.0, 4.5, 1.8, kw["plan"], 0.0, kw["plan_dt"])
    with pytest.raises(BadMessage):
        bus.decode(bus.encode(make_obs(others=(v,))), bus.Observation)


def test_rejects_wrong_version_and_step():
    with pytest.raises(BadMessage) as e:
        bus.decode(bus.encode(make_cmd(version=bus.SCHEMA_VERSION + 1)), bus.Command)
    assert e.value.reason == "version"
    with pytest.raises(BadMessage) as e:
        bus.decode(bus.encode(make_cmd(step=-1)), bus.Command)
    assert e.value.reason == "bad_step"


@pytest.mark.parametrize("payload", [b"", b"\x00\x01garbage", msgspec.msgpack.encode({"type": "cmd"}),
                                     msgspec.msgpack.encode([1, 2, 3])])
def test_rejects_malformed(payload):
    with pytest.raises(BadMessage) as e:
        bus.decode(payload, bus.Command)
    assert e.value.reason == "malformed"


def test_an_observation_is_not_a_command():
    with pytest.raises(BadMessage):
        bus.decode(bus.encode(make_obs()), bus.Command)


def test_key_expressions():
    assert bus.key_obs("r", "av0") == "cosim/r/av/av0/obs"
    assert bus.av_from_key(bus.key_cmd("r", "av7")) == "av7"
    assert bus.av_from_key(bus.key_alive("r", "av7")) == "av7"


@pytest.mark.slow
def test_two_peers_on_loopback(sim_session, endpoint):
    """A real controller process answers real observations over zenoh, one command per step."""
    run = "t-peers"
    token = sim_session.liveliness().declare_token(bus.key_sim(run))
    sub = sim_session.declare_subscriber(f"cosim/{run}/av/*/cmd", zenoh.handlers.FifoChannel(256))
    pub = sim_session.declare_publisher(bus.key_obs(run, "av0"))
    proc = spawn_controller(run, ["av0"], endpoint)
    try:
        wait_alive(sim_session, run, ["av0"])
        got = []
        for k in range(20):
            pub.put(bus.encode(make_obs(run=run, step=k)))
            t0 = time.monotonic()
            while True:
                s = sub.try_recv()
                if s is not None:
                    got.append(bus.decode(s.payload.to_bytes(), bus.Command))
                    break
                assert time.monotonic() - t0 < 10, f"no command for step {k}"
                time.sleep(0.0005)
        assert [c.step for c in got] == list(range(20))
        assert all(c.run == run and c.av == "av0" and c.throttle > 0 for c in got)  # goal ahead: accelerate
        assert all(abs(c.steer) < 0.2 for c in got)
    finally:
        token.undeclare()  # the controller exits when the simulator's token goes away
        rc = proc.wait(timeout=20)
    assert rc == 0, proc.stderr.read()


@pytest.mark.slow
def test_controller_skips_malformed_observation(sim_session, endpoint):
    run = "t-bad"
    token = sim_session.liveliness().declare_token(bus.key_sim(run))
    sub = sim_session.declare_subscriber(f"cosim/{run}/av/*/cmd", zenoh.handlers.FifoChannel(256))
    pub = sim_session.declare_publisher(bus.key_obs(run, "av0"))
    proc = spawn_controller(run, ["av0"], endpoint)
    try:
        wait_alive(sim_session, run, ["av0"])
        pub.put(b"not msgpack")
        pub.put(bus.encode(make_obs(run=run, step=0, ego=(math.nan, 0.0, 0.0, 0.0, 0.0))))
        time.sleep(0.2)
        assert sub.try_recv() is None  # nothing answered for garbage
        pub.put(bus.encode(make_obs(run=run, step=1)))
        t0 = time.monotonic()
        while (s := sub.try_recv()) is None:
            assert time.monotonic() - t0 < 10
            time.sleep(0.001)
        assert bus.decode(s.payload.to_bytes(), bus.Command).step == 1
    finally:
        token.undeclare()
        proc.wait(timeout=20)
    assert "rejected observation" in proc.stderr.read()
