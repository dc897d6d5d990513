"""Fault-injection controllers (fakes shipped in the package, for fault tests and bench/faults.py).

``slow``: the reference controller, but every ``COSIM_SLOW_EVERY``-th step (default 10) it sleeps
``COSIM_SLOW_MS`` milliseconds (default 500) before answering: longer than the default deadline.
``crash``: the reference controller, but ``act`` raises on every ``COSIM_SLOW_EVERY``-th step.
"""

from __future__ import annotations

import os
import time

from controllers.base import Action, Controller
from controllers.reference import ReferenceController
from controllers.registry import register
from cosim.core.bus import Observation


class SlowController(ReferenceController):
    """Misses its deadline on purpose every N steps."""

    name = "slow"

    def __init__(self, seed: int = 0) -> None:
        super().__init__(seed)
        self.every = int(os.environ.get("COSIM_SLOW_EVERY", "10"))
        self.sleep_s = float(os.environ.get("COSIM_SLOW_MS", "500")) / 1e3

    def act(self, obs: Observation) -> Action:
        """Answer like the reference controller, late on every N-th step."""
        if obs.step % self.every == self.every - 1:
            time.sleep(self.sleep_s)
        return super().act(obs)


class CrashingController(ReferenceController):
    """Raises inside ``act`` every N steps (the process must survive and keep serving)."""

    name = "crash"

    def __init__(self, seed: int = 0) -> None:
        super().__init__(seed)
        self.every = int(os.environ.get("COSIM_SLOW_EVERY", "10"))

    def act(self, obs: Observation) -> Action:
        """Answer like the reference controller, or raise on every N-th step."""
        if obs.step % self.every == self.every - 1:
            raise RuntimeError(f"injected failure at step {obs.step}")
        return super().act(obs)


@register("slow", "fault injection: the reference controller, late every N-th step (COSIM_SLOW_EVERY/_MS)")
def _slow(seed: int) -> Controller:
    return SlowController(seed)


@register("crash", "fault injection: the reference controller, raising every N-th step (COSIM_SLOW_EVERY)")
def _crash(seed: int) -> Controller:
    return CrashingController(seed)
