"""docs/examples: the zenoh config files parse, and router.py routes between clients (plain TCP and the
documented TLS + access-control setup, with certificates made in the test)."""

import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from cosim.core import bus

EXAMPLES = Path(__file__).resolve().parent.parent / "docs" / "examples"
CONFIGS = sorted(EXAMPLES.glob("*.json5"))


def test_the_examples_exist():
    assert {p.name for p in CONFIGS} >= {"router.json5", "sim-tls.json5", "controller-tls.json5"}
    assert (EXAMPLES / "router.py").is_file()


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_config_parses(path):
    conf = zenoh.Config.from_file(str(path))
    assert conf.get_json("mode") in ('"router"', '"client"')
    assert '"tls/' in conf.get_json("listen/endpoints") + conf.get_json("connect/endpoints")
    bus.zenoh_config(bus.BusConfig(config_file=path))  # what --config does


def start_router(*args, cwd=None):
    proc = subprocess.Popen(
        [sys.executable, str(EXAMPLES / "router.py"), *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline()  # printed once the session is open (readiness, not sleep)
    if "ready" not in line:
        proc.kill()
        raise AssertionError(f"router did not start: {line!r} {proc.stderr.read()}")
    return proc


def stop_router(proc):
    proc.terminate()
    assert proc.wait(timeout=10) == 0, proc.stderr.read()


def client(endpoint):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def put_until_received(session, sub, key, payload, timeout=5.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        session.put(key, payload)
        t1 = time.monotonic()
        while time.monotonic() - t1 < 0.05:
            s = sub.try_recv()
            if s is not None:
                return s
            time.sleep(0.002)
    return None


def test_router_routes_between_two_clients():
    endpoint = f"tcp/127.0.0.1:{bus.free_tcp_port()}"
    router = start_router("--listen", endpoint)
    try:
        with client(endpoint) as a, client(endpoint) as b:
            sub = a.declare_subscriber("cosim/r/av/av0/obs", zenoh.handlers.FifoChannel(16))
            s = put_until_received(b, sub, "cosim/r/av/av0/obs", b"hello")
            assert s is not None and s.payload.to_bytes() == b"hello"
            assert not list(a.info.peers_zid())  # clients: nothing but the router in between
            assert len(list(a.info.routers_zid())) == 1
    finally:
        stop_router(router)


def test_documented_tls_setup(tmp_path, monkeypatch):
    """router.json5 + sim-tls.json5 + controller-tls.json5 as docs/multihost.md uses them.

    Certificates land in ``certs/`` of the working directory (the files' relative paths); only the
    endpoints are overridden (``--listen`` / ``--connect``) to a free loopback port.
    """
    pytest.importorskip("cryptography")
    from test_tls import make_ca, make_leaf

    certs = tmp_path / "certs"
    certs.mkdir()
    ca = make_ca(certs, "ca")
    for stem, cn in [("router", "cosim-router"), ("sim", "cosim-sim"), ("controller", "cosim-controller")]:
        make_leaf(certs, cn, ca, stem)
    endpoint = f"tls/127.0.0.1:{bus.free_tcp_port()}"
    router = start_router(str(EXAMPLES / "router.json5"), "--listen", endpoint, cwd=tmp_path)
    monkeypatch.chdir(tmp_path)

    def session(name):
        return bus.open_session(bus.BusConfig(connect=(endpoint,), config_file=EXAMPLES / name))

    try:
        with session("sim-tls.json5") as sim, session("controller-tls.json5") as ctl:
            cmds = sim.declare_subscriber("cosim/*/av/*/cmd", zenoh.handlers.FifoChannel(64))
            obs = ctl.declare_subscriber("cosim/*/av/*/obs", zenoh.handlers.FifoChannel(64))
            # observations: simulator → controller; commands: controller → simulator
            assert put_until_received(sim, obs, "cosim/r/av/av0/obs", b"obs") is not None
            assert put_until_received(ctl, cmds, "cosim/r/av/av0/cmd", b"cmd") is not None
            # the router's access control: nobody holding the simulator's certificate sends commands, no
            # controller sends observations. Each forged put is followed by a probe on the same route.
            with session("sim-tls.json5") as forger, session("controller-tls.json5") as watcher:
                sim_probe = sim.declare_subscriber("cosim/r/probe", zenoh.handlers.FifoChannel(16))
                w_obs = watcher.declare_subscriber("cosim/*/av/*/obs", zenoh.handlers.FifoChannel(16))
                w_probe = watcher.declare_subscriber("cosim/r/probe2", zenoh.handlers.FifoChannel(16))
                assert put_until_received(forger, sim_probe, "cosim/r/probe", b"up") is not None
                assert put_until_received(ctl, w_probe, "cosim/r/probe2", b"up") is not None
                forger.put("cosim/r/av/av0/cmd", b"forged")
                forger.put("cosim/r/probe", b"flush")
                ctl.put("cosim/r/av/av0/obs", b"forged")
                ctl.put("cosim/r/probe2", b"flush")
                assert put_until_received(forger, sim_probe, "cosim/r/probe", b"again") is not None
                assert put_until_received(ctl, w_probe, "cosim/r/probe2", b"again") is not None
                assert cmds.try_recv() is None, "the router let a forged command through"
                assert w_obs.try_recv() is None, "the router let a forged observation through"
    finally:
        stop_router(router)
