"""The headings' cosine and sine and the signed speed of predicted states, computed once per decision."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Heading:
    """``cos h``, ``sin h`` and the signed speed of predicted states, each ``[..., T]``.

    Computed once per decision (:meth:`of`) and read by every term that needs them, instead of a cosine and
    a sine of the same headings per term; the values are those each term would compute (same operations).
    """

    cos: np.ndarray
    sin: np.ndarray
    speed: np.ndarray
    """``vx cos h + vy sin h`` (:func:`cosim.core.dynamics.speed`)."""

    @classmethod
    def of(cls, states: np.ndarray, cos: np.ndarray | None = None, sin: np.ndarray | None = None) -> Heading:
        """From states ``[..., T, 5]`` (and their headings' cosine and sine, if already computed)."""
        h = states[..., 4]
        c = np.cos(h) if cos is None else cos
        s = np.sin(h) if sin is None else sin
        return cls(c, s, states[..., 2] * c + states[..., 3] * s)
