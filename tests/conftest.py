import os
import subprocess
import sys
import time

import pytest
import zenoh
from hypothesis import settings

from cosim.core import bus

# Property tests draw the same examples on every run (same seed, same result: a CI run cannot go red on a
# newly drawn case); `HYPOTHESIS_PROFILE=explore make test` draws new ones, and a case it finds becomes an
# @example (tests/test_segmenter.py has two).
settings.register_profile("repeatable", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))


def pytest_sessionstart(session):
    """The controllers' compiled loops into numba's cache before any test starts controller processes."""
    from controllers.registry import precompile

    precompile()


@pytest.fixture
def endpoint():
    """A free loopback TCP endpoint."""
    return f"tcp/127.0.0.1:{bus.free_tcp_port()}"


@pytest.fixture
def sim_session(endpoint):
    """A zenoh peer listening on loopback, multicast scouting off (the simulator's side)."""
    with bus.open_session(bus.BusConfig(listen=(endpoint,))) as s:
        yield s


def spawn_controller(run, avs, endpoint, controller="reference", extra=()):
    argv = [sys.executable, "-m", "cosim", "controller", "--run", run, "--controller", controller,
            "--connect", endpoint, "--wait-s", "60", *extra]
    for av in avs:
        argv += ["--av", av]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_alive(session, run, avs, timeout=60.0):
    """Block until every AV's liveliness token is visible (readiness, not sleep)."""
    seen = set()
    sub = session.liveliness().declare_subscriber(f"cosim/{run}/ctl/*", history=True)
    t0 = time.monotonic()
    try:
        while not set(avs) <= seen:
            s = sub.try_recv()
            if s is None:
                if time.monotonic() - t0 > timeout:
                    raise TimeoutError(f"controllers not alive: {set(avs) - seen}")
                time.sleep(0.005)
                continue
            if s.kind == zenoh.SampleKind.PUT:
                seen.add(bus.av_from_key(s.key_expr))
    finally:
        sub.undeclare()
