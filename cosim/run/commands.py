"""Command sources (bus → plant): where a step's commands come from, chosen once when the run is set up.

- :class:`LiveBus`: the controllers' commands on zenoh, waited for up to the deadline and checked (run,
  AV, authority token, step, duplicates, size, action bounds); every rejection is counted and logged.
- :class:`Recorded`: the commands a recorded run applied, step by step from its ``bus.log`` (``cosim replay``).
- :class:`SumoDriver`: no commands at all; SUMO's own driver model drives every AV (``--controller sumo``).

The clock calls the same three methods on each: :meth:`~CommandSource.publish` an observation,
:meth:`~CommandSource.collect` the step's commands, and :meth:`~CommandSource.missing` for an AV without one.
"""

from __future__ import annotations

import hmac
import os
import time
from contextlib import ExitStack
from typing import Any, Protocol

from cosim.core import bus as busmod
from cosim.core.bus import BusConfig, Command
from cosim.core.dynamics import VehicleParams
from cosim.core.errors import BadMessage

MAX_EVENTS = 32
"""A command carrying more controller events than this is rejected (``oversized``)."""
MAX_EVENT_CHARS = 8192
"""Longest controller event accepted [characters]."""
SPIN_S = 0.002
"""How long the wait for commands busy-polls before it sleeps between polls [s]."""


class CommandSource(Protocol):
    """Where a step's commands come from."""

    dropped: int
    """Valid commands for another step."""
    rejected: dict[str, int]
    """Invalid payloads by reason."""
    rtt_ms: list[float]
    """Observation published → command received, per accepted command [ms]."""

    def publish(self, k: int, av: str, payload: bytes) -> None:
        """Send step ``k``'s observation of ``av`` to its controller."""

    def collect(self, k: int, active: list[str], t_pub: float) -> dict[str, Command]:
        """Step ``k``'s commands of the AVs in ``active`` (observations published at ``t_pub``)."""

    def missing(self, av: str) -> str | None:
        """Why ``av`` has no command (a fallback reason), or None when SUMO's driver drives it by design."""


class SumoDriver:
    """``--controller sumo``: no bus, no commands; SUMO's driver model drives every AV."""

    def __init__(self) -> None:
        self.dropped = 0
        self.rejected: dict[str, int] = {}
        self.rtt_ms: list[float] = []

    def publish(self, k: int, av: str, payload: bytes) -> None:
        """Nobody listens."""

    def collect(self, k: int, active: list[str], t_pub: float) -> dict[str, Command]:
        """None."""
        return {}

    def missing(self, av: str) -> str | None:
        """SUMO drives it: not a fallback."""
        return None


class Recorded:
    """``cosim replay``: the commands a recorded run applied at each step, in their recorded order."""

    def __init__(self, by_step: dict[int, list[bytes]], rec: Any) -> None:
        self.by_step = by_step
        self.rec = rec
        self.dropped = 0
        self.rejected: dict[str, int] = {}
        self.rtt_ms: list[float] = []

    def publish(self, k: int, av: str, payload: bytes) -> None:
        """Nobody listens."""

    def collect(self, k: int, active: list[str], t_pub: float) -> dict[str, Command]:
        """The commands recorded as applied at step ``k`` (logged again as applied)."""
        cmds = {}
        for payload in self.by_step.get(k, []):
            cmd = busmod.decode(payload, Command)
            cmds[cmd.av] = cmd
            self.rec.message("cmd", k, cmd.av, payload)
        return cmds

    def missing(self, av: str) -> str | None:
        """The recorded run applied none: the AV gets the fallback, as in a run without its controller."""
        return "no_controller"


class LiveBus:
    """The controllers on zenoh: publish observations, wait for their commands up to the deadline, check them.

    Build with :meth:`open`; the constructor takes the opened subscriber and publishers (tests pass their own).
    """

    def __init__(self, run_id: str, params: dict[str, VehicleParams], tokens: dict[str, str], rec: Any,
                 deadline_ms: float, cmd_sub: Any, obs_pub: dict[str, Any]) -> None:
        self.run_id = run_id
        self.params = params
        self.tokens = tokens
        self.rec = rec
        self.deadline_s = deadline_ms / 1e3
        self.cmd_sub = cmd_sub
        self.obs_pub = obs_pub
        self.alive: set[str] = set()
        """AVs whose controller's liveliness token is visible."""
        self.dropped = 0
        self.rejected: dict[str, int] = {}
        self.rtt_ms: list[float] = []
        self.step: int | None = None
        """The last step whose observations went out (None before the first)."""

    @classmethod
    def open(cls, stack: ExitStack, bus_cfg: BusConfig, run_id: str, params: dict[str, VehicleParams],
             tokens: dict[str, str], rec: Any, deadline_ms: float, dt: float) -> LiveBus:
        """Open the session, the simulator's token, the liveliness watch, the publishers and the subscriber."""
        import zenoh

        session = stack.enter_context(busmod.open_session(bus_cfg))
        token = session.liveliness().declare_token(busmod.key_sim(run_id))
        stack.callback(token.undeclare)
        cmd_sub = session.declare_subscriber(f"cosim/{run_id}/av/*/cmd", zenoh.handlers.FifoChannel(1 << 16))
        obs_pub = {av: session.declare_publisher(busmod.key_obs(run_id, av)) for av in params}
        src = cls(run_id, params, tokens, rec, deadline_ms, cmd_sub, obs_pub)

        def on_alive(sample: zenoh.Sample) -> None:
            av = busmod.av_from_key(sample.key_expr)
            k = src.step or 0
            if sample.kind == zenoh.SampleKind.DELETE:
                src.alive.discard(av)
                rec.event("controller_lost", k, float(k * dt), av=av)
            else:
                src.alive.add(av)
                if src.step is not None:
                    rec.event("controller_joined", k, float(k * dt), av=av)

        alive_sub = session.liveliness().declare_subscriber(f"cosim/{run_id}/ctl/*", on_alive, history=True)
        stack.callback(alive_sub.undeclare)
        return src

    def publish(self, k: int, av: str, payload: bytes) -> None:
        """Put the observation on ``cosim/<run>/av/<av>/obs``."""
        self.step = k
        self.obs_pub[av].put(payload)

    def missing(self, av: str) -> str | None:
        """``no_controller`` if its controller is gone, else ``deadline``."""
        return "no_controller" if av not in self.alive else "deadline"

    def collect(self, k: int, active: list[str], t_pub: float) -> dict[str, Command]:
        """Wait for cmd_k of each active AV whose controller is alive, until the deadline after ``t_pub``."""
        waiting = {av for av in active if av in self.alive}
        if not waiting:
            return {}
        got: dict[str, Command] = {}
        deadline = t_pub + self.deadline_s
        spin_until = t_pub + SPIN_S
        while True:
            sample = self.cmd_sub.try_recv()
            if sample is None:
                now = time.perf_counter()
                if len(got) >= len(waiting) or now > deadline:
                    return got
                if now > spin_until:
                    time.sleep(0.0001)
                else:
                    os.sched_yield()  # spin, but let a contending controller process run
                continue
            cmd = self.accept(k, sample.payload.to_bytes(), busmod.av_from_key(sample.key_expr), got)
            if cmd is None:
                continue
            got[cmd.av] = cmd
            self.rtt_ms.append((time.perf_counter() - t_pub) * 1e3)
            if len(got) >= len(waiting):
                return got

    def accept(self, k: int, payload: bytes, key_av: str, got: dict[str, Command]) -> Command | None:
        """Check one payload for step ``k``; every rejection is counted by reason and logged, never applied."""
        try:
            cmd = busmod.decode(payload, Command)
        except BadMessage as e:
            return self._reject(k, e.reason, key_av, payload)
        if cmd.run != self.run_id or cmd.av != key_av or cmd.av not in self.params:
            return self._reject(k, "wrong_run_or_av", key_av, payload)
        if self.tokens and not hmac.compare_digest(cmd.token, self.tokens[cmd.av]):
            return self._reject(k, "bad_token", key_av, payload)
        if cmd.step != k:
            self.dropped += 1
            self.rec.message("dropped", k, key_av, payload)
            return None
        if cmd.av in got:
            return self._reject(k, "duplicate", key_av, payload)
        if len(cmd.events) > MAX_EVENTS or any(len(e) > MAX_EVENT_CHARS for e in cmd.events):
            return self._reject(k, "oversized", key_av, payload)
        p = self.params[cmd.av]
        if abs(cmd.throttle) > p.max_accel * (1 + 1e-9) or abs(cmd.steer) > p.max_steer * (1 + 1e-9):
            return self._reject(k, "out_of_range", key_av, payload)
        self.rec.message("cmd", k, key_av, payload)
        return cmd

    def _reject(self, k: int, reason: str, av: str, payload: bytes) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self.rec.message("rejected", k, av, payload, reason)
