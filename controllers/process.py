"""The controller process: ``cosim controller --run RUN --av AV --controller NAME [bus flags]``.

It subscribes to the observations of its AVs, answers each with a command for the same step, and
declares one liveliness token per AV once it is ready (the simulator waits for these tokens before
step 0). It exits when the simulator's liveliness token goes away, or when the simulator never shows
up within ``wait_s``.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from dataclasses import dataclass, field

from controllers.registry import make_controller
from cosim.core.bus import (
    SCHEMA_VERSION,
    BusConfig,
    Command,
    Observation,
    decode,
    encode,
    key_alive,
    key_cmd,
    key_obs,
    key_sim,
    open_session,
)
from cosim.core.errors import BadMessage, UserError


@dataclass(frozen=True)
class ControllerProcessConfig:
    """Everything one controller process needs."""

    run: str
    """Run id, as printed by ``cosim run``."""
    avs: tuple[str, ...]
    """AV ids this process drives."""
    controller: str
    """Registered controller name (``cosim run --help`` lists them)."""
    seed: int = 0
    """Seed of the controller's own generator."""
    bus: BusConfig = field(default_factory=BusConfig)
    token: str = ""
    """Authority token the simulator handed out for these AVs."""
    wait_s: float = 120.0
    """Give up if the simulator has not appeared after this long [s]."""
    spin_s: float = 0.003
    """Busy-poll this long [s] after each command before sleeping: a sleeping process wakes slowly
    (a millisecond or more on a small VM), which would add to every step's round trip; longer spins steal
    the cores from SUMO and the other AVs' controllers in multi-AV runs."""


def main(cfg: ControllerProcessConfig) -> int:
    """Run the controller loop until the simulator goes away; returns the exit code."""
    try:
        ctrls = {av: make_controller(cfg.controller, cfg.seed + i) for i, av in enumerate(cfg.avs)}
    except KeyError as e:
        raise UserError(f"--controller: {e.args[0]}") from None
    import zenoh

    with open_session(cfg.bus) as session:
        sim_seen = threading.Event()
        sim_gone = threading.Event()

        def on_sim(sample: zenoh.Sample) -> None:
            (sim_gone if sample.kind == zenoh.SampleKind.DELETE else sim_seen).set()

        watch = session.liveliness().declare_subscriber(key_sim(cfg.run), on_sim, history=True)
        subs = {
            av: session.declare_subscriber(key_obs(cfg.run, av), zenoh.handlers.FifoChannel(1024)) for av in cfg.avs
        }
        pubs = {av: session.declare_publisher(key_cmd(cfg.run, av)) for av in cfg.avs}
        last = dict.fromkeys(cfg.avs, -1)
        # tokens last: when the simulator sees them, the subscribers above are already declared
        tokens = [session.liveliness().declare_token(key_alive(cfg.run, av)) for av in cfg.avs]
        t_start = time.monotonic()
        idle_since = time.perf_counter()
        rejected = 0
        try:
            while not sim_gone.is_set():
                if not sim_seen.is_set() and time.monotonic() - t_start > cfg.wait_s:
                    print(
                        f"cosim controller: no simulator for run {cfg.run!r} after {cfg.wait_s:.0f} s", file=sys.stderr
                    )
                    return 1
                busy = False
                for av in cfg.avs:
                    obs = _newest(subs[av], cfg, av)
                    if obs is None:
                        continue
                    if isinstance(obs, BadMessage):
                        rejected += 1
                        print(f"cosim controller: rejected observation for {av}: {obs}", file=sys.stderr)
                        continue
                    if obs.step <= last[av]:
                        continue
                    busy = True
                    ctrl = ctrls[av]
                    t0 = time.perf_counter()
                    if last[av] < 0:
                        ctrl.reset(obs)
                    try:
                        a = ctrl.act(obs)
                    except UserError as e:  # the run asks what the controller cannot do (e.g. another period)
                        raise UserError(f"--controller {cfg.controller} on {av}: {e}") from None
                    except Exception as e:  # the simulator falls back for this step; keep serving
                        print(
                            f"cosim controller: {cfg.controller} failed on {av} step {obs.step}: {e!r}", file=sys.stderr
                        )
                        last[av] = obs.step
                        continue
                    ms = (time.perf_counter() - t0) * 1e3
                    last[av] = obs.step
                    events = tuple(json.dumps(e, default=str) for e in ctrl.take_events())
                    cmd = Command(
                        SCHEMA_VERSION, cfg.run, obs.step, obs.t, av, a.throttle, a.steer, ms, cfg.token, events,
                        a.plan, a.plan_dt,
                    )
                    pubs[av].put(encode(cmd))
                now = time.perf_counter()
                if busy:
                    idle_since = now
                elif now - idle_since > cfg.spin_s:
                    time.sleep(0.0002)
                else:
                    os.sched_yield()
        finally:
            for t in tokens:
                t.undeclare()
            watch.undeclare()
    return 0


def _newest(sub: object, cfg: ControllerProcessConfig, av: str) -> Observation | BadMessage | None:
    """Drain the subscriber; the newest valid observation (a controller that fell behind skips ahead)."""
    newest: Observation | BadMessage | None = None
    while (sample := sub.try_recv()) is not None:  # type: ignore[attr-defined]
        try:
            obs = decode(sample.payload.to_bytes(), Observation)
        except BadMessage as e:
            newest = e if newest is None else newest
            continue
        if obs.run != cfg.run or obs.av != av:
            continue
        if newest is None or isinstance(newest, BadMessage) or obs.step > newest.step:
            newest = obs
    return newest
