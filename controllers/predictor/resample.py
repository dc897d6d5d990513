"""A predictor trained at one period run at an integer multiple of it: :class:`Resampled`.

The predictor is ``p(a | S; φ)`` and a one-step transition ``S' = f(S, a) + ε``, ``ε ~ N(0, Σ(S))``, at its
training period ``dt₀``. A run whose control period is ``k dt₀`` holds each command for the whole period
(the plant's zero-order hold), so the action is held for ``k`` training steps: the action distribution at a
state is the predictor's own, and the state noise of one control period is that of ``k`` independent
training steps, ``k Σ(S)`` (std × √k). Subsampling the predictor's trajectory instead (``k`` actions per
period) would describe commands the plant never receives. docs/predictor.md.
"""

from __future__ import annotations

import math
from typing import Any

from .errors import PredictorError

PERIOD_TOL = 1e-6
"""A period counts as an integer multiple of the training period within this relative error [-]."""


def multiple(period: float, trained: float) -> int | None:
    """``k`` when ``period`` [s] is ``k ≥ 1`` times ``trained`` [s] (within :data:`PERIOD_TOL`), else ``None``."""
    k = round(period / trained)
    return k if k >= 1 and abs(period - k * trained) <= PERIOD_TOL * period else None


class Resampled:
    """``pred`` (trained at ``pred.dt``) at the control period ``dt``, an integer multiple: action held, noise × √k.

    Everything else is the wrapped predictor's (its encoder, heads and weights are shared, not copied).
    Online refinement of its weights (``VFEConfig.refine_predictor``) is refused: its loss is the one-step
    likelihood at the training period.
    """

    def __init__(self, pred: Any, dt: float) -> None:
        k = multiple(float(dt), float(pred.dt))
        if k is None:
            raise PredictorError(None, f"a predictor trained at {float(pred.dt):g} s cannot run at {float(dt):g} s "
                                 f"(not an integer multiple of its period)")
        self.pred = pred
        """The wrapped predictor."""
        self.k = k
        """Training periods per control period."""
        self.dt = k * float(pred.dt)
        """The control period [s]."""
        self._scale = math.sqrt(k)

    def __getattr__(self, name: str) -> Any:
        pred = self.__dict__.get("pred")
        if pred is None:
            raise AttributeError(name)
        return getattr(pred, name)

    @property
    def state_noise_std(self) -> Any:
        """Σ^½ of one control period ``[5]``: the training period's × √k."""
        return self.pred.state_noise_std * self._scale

    @property
    def log_noise_std(self) -> Any:
        """``log`` of :attr:`state_noise_std` (the fast path of ``NumpyPredictor`` reads it)."""
        return self.pred.log_noise_std.detach() + math.log(self._scale)

    def noise_std(self, states: Any, goals: Any) -> Any:
        """Per-state Σ^½(S) of one control period ``[B, 5]``."""
        return self.pred.noise_std(states, goals) * self._scale

    def action_distribution(self, states: Any, goals: Any) -> Any:
        """The wrapped predictor's ``p(a | S; φ)``: the action is held over the period."""
        return self.pred.action_distribution(states, goals)

    def loss(self, *args: Any, **kwargs: Any) -> Any:
        """Refused: the one-step loss is at the training period (class docstring)."""
        raise PredictorError(None, f"a predictor resampled from {float(self.pred.dt):g} s to {self.dt:g} s is not "
                             f"refined online (VFEConfig.refine_predictor)")
