"""Numpy references the tests compare the controllers' compiled terms with (no production code uses them)."""

from __future__ import annotations

import numpy as np

from controllers.preference import Heading, Scene
from cosim.core.dynamics import wrap_angle


def goal_terms(states: np.ndarray, scene: Scene, lateral: float = 1.0,
               heading: Heading | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Funnel distance to the goal [m], heading error in [0, 1], and speed [m/s]; each ``[..., T]``.

    For a spot, ``d = sqrt(u² + (k w)²)`` with ``(u, w)`` the position in the spot's frame; for an exit
    the Euclidean distance (k = 1).
    """
    gx, gy, gh = scene.goal
    dx, dy = states[..., 0] - gx, states[..., 1] - gy
    if scene.spot:
        c, s = np.cos(gh), np.sin(gh)
        d = np.hypot(c * dx + s * dy, lateral * (c * dy - s * dx))
    else:
        d = np.hypot(dx, dy)
    dh = wrap_angle(states[..., 4] - gh)
    e_h = np.abs(np.sin(dh)) if scene.spot else 0.5 * (1.0 - np.cos(dh))
    return d, e_h, np.abs((Heading.of(states) if heading is None else heading).speed)


