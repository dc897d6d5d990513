"""The simulator's AV plant under a scenario's mismatch: the bicycle model behind a non-ideal actuator.

:func:`cosim.core.dynamics.step_one` stays the one kernel; the mismatch is a transformation of the
applied action before it (gains, offset, delay) and a term on the acceleration (drag). Per step, with the
applied action ``(throttle, steer)`` of ``delay_steps`` steps ago and the current signed speed ``v``::

    throttle' = clip(throttle_gain · throttle, ±max_accel) − drag · v
    steer'    = clip(steer_gain · steer + steer_offset, ±max_steer)

The gains come before the clip: an actuator saturates at its physical limit whatever the gain, so a
gain above 1 cannot push it past the bound and a gain below 1 shrinks even a full command. The kernel
clips ``throttle'`` to ``±max_accel`` again: the total acceleration, drag included, stays within the
bound the model declares. The delay is a FIFO of ``delay_steps`` applied actions per AV; before the
first command arrives the plant applies the braking action (:func:`~cosim.core.dynamics.braking_action`,
``[0, 0]`` at standstill): the actuator holds the vehicle, as the simulator's fallback does.

A nominal AV (every field at its default) has no :class:`Plant`: the clock calls the kernel directly,
the same operations as without a ``[plant]`` table.
"""

from __future__ import annotations

from collections import deque
from typing import Any

from cosim.core import dynamics
from cosim.core.errors import UserError
from cosim.core.mismatch import Mismatch


class Plant:
    """One AV's mismatched plant: the delay FIFO and the action transformation around the kernel."""

    def __init__(self, mismatch: Mismatch) -> None:
        self.mismatch = mismatch
        """The AV's mismatch."""
        self.queue: deque[tuple[float, float] | None] = deque([None] * mismatch.delay_steps)
        """Applied actions not yet in effect, oldest first (None: before the first command)."""

    def effective(self, state: Any, action: Any, p: dynamics.VehicleParams, dt: float) -> tuple[float, float]:
        """The action the kernel steps with this step, given the one applied now (advances the FIFO)."""
        m = self.mismatch
        thr, steer = (float(c) for c in action)
        if m.delay_steps:
            self.queue.append((thr, steer))
            held = self.queue.popleft()
            thr, steer = dynamics.braking_action(state, p, dt).tolist() if held is None else held
        thr = min(max(m.throttle_gain * thr, -p.max_accel), p.max_accel)
        if m.drag:
            thr -= m.drag * dynamics.speed_one(state)
        steer = min(max(m.steer_gain * steer + m.steer_offset, -p.max_steer), p.max_steer)
        return thr, steer

    def step(self, state: Any, action: Any, p: dynamics.VehicleParams, dt: float,
             noise: Any = None) -> tuple[float, float, float, float, float]:
        """One plant step: :func:`~cosim.core.dynamics.step_one` on the :meth:`effective` action."""
        return dynamics.step_one(state, self.effective(state, action, p, dt), p, dt, noise)


def plants(scen: Any, steps: int) -> dict[str, Plant]:
    """A :class:`Plant` for every AV of ``scen`` whose mismatch is not nominal (``[av.plant]`` over ``[plant]``).

    Raises :class:`UserError` when a delay is not shorter than the run's ``steps`` (``--steps`` may cut it).
    """
    out = {}
    for i, av in enumerate(scen.avs):
        m = av.plant or scen.plant
        if m.delay_steps >= steps:
            fld = f"av[{i}].plant.delay_steps" if av.plant else "plant.delay_steps"
            raise UserError(f"{scen.source}: field '{fld}' = {m.delay_steps}: expected fewer steps than the "
                            f"run's {steps}")
        if not m.nominal:
            out[av.id] = Plant(m)
    return out
