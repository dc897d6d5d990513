"""Plant mismatch: how the simulator's AV plant differs from the bicycle model the controllers assume.

Scenario data (``[plant]`` and ``[av.plant]``), applied by the simulator only (:mod:`cosim.run.plant`) and
never sent to a controller. The defaults are the nominal plant: the controllers' own model.
"""

from __future__ import annotations

from dataclasses import dataclass, fields


@dataclass(frozen=True)
class Mismatch:
    """One AV's actuator and resistance mismatch."""

    throttle_gain: float = 1.0
    """The plant's acceleration is this times the commanded throttle [-]."""
    steer_gain: float = 1.0
    """The plant's wheel angle is this times the commanded steering angle [-]."""
    steer_offset: float = 0.0
    """Added to the wheel angle after the gain [rad]."""
    delay_steps: int = 0
    """Commands take effect this many steps after they are applied [steps]."""
    drag: float = 0.0
    """Speed-proportional deceleration ``drag · v`` added to the acceleration [1/s]."""

    @property
    def nominal(self) -> bool:
        """True when every field is its default: the plant is the controllers' model."""
        return self == Mismatch()


MISMATCH_FIELDS = tuple(f.name for f in fields(Mismatch))
"""The field names of :class:`Mismatch`, in declaration order."""
