"""Reference controller: pure pursuit to the goal, braking for obstacles ahead.

A baseline that needs no model, so the lockstep loop can be tested before the AIF controller. For a
spot it aims first at a staging point on the spot's axis in the aisle, then drives in front-first and
stops; for a segment exit it drives through at cruise speed.
"""

from __future__ import annotations

import math

import numpy as np

from controllers.base import Action, Controller, others_array, params_of
from controllers.registry import register
from cosim.core.bus import Observation
from cosim.core.dynamics import speed, wrap_angle

LOOKAHEAD_MIN = 2.0
"""Smallest pure-pursuit look-ahead distance [m]."""
LOOKAHEAD_GAIN = 0.8
"""Look-ahead grows with speed: ``Ld = max(LOOKAHEAD_MIN, gain · v)`` [s]."""
STAGING = 6.0
"""Distance of the staging point from the spot centre, along the spot's axis into the aisle [m]."""
PARK_SPEED = 1.5
"""Speed cap on the final approach into a spot [m/s]."""
CRUISE_SPEED = 3.0
"""Speed cap inside a lot [m/s]."""
SPEED_GAIN = 2.0
"""Proportional gain of the speed loop [1/s]."""
TIME_HEADWAY = 1.5
"""Keep at least this much time [s] to an obstacle in the corridor ahead."""
STANDSTILL_GAP = 1.0
"""Gap [m] kept to an obstacle ahead at standstill."""


class ReferenceController(Controller):
    """Pure pursuit with a staging point for spots, and corridor braking."""

    name = "reference"

    def __init__(self, seed: int = 0) -> None:
        self._staged = False

    def reset(self, obs: Observation) -> None:
        """Start a new approach."""
        self._staged = False

    def act(self, obs: Observation) -> Action:
        """Steer toward the current target point and track a speed that ends at the goal."""
        p = params_of(obs)
        ego = np.asarray(obs.ego, dtype=float)
        x, y, h = ego[0], ego[1], ego[4]
        v = float(speed(ego))
        gx, gy, gh = obs.goal
        dist_goal = math.hypot(gx - x, gy - y)

        if obs.goal_kind == "spot":
            sx, sy = gx - STAGING * math.cos(gh), gy - STAGING * math.sin(gh)
            if not self._staged and math.hypot(sx - x, sy - y) < 1.5:
                self._staged = True
            tx, ty = (gx, gy) if self._staged else (sx, sy)
            v_cap = PARK_SPEED if self._staged else CRUISE_SPEED
            # slow to a stop at the spot centre: v = sqrt(2 a d), gently
            v_des = min(v_cap, math.sqrt(2 * 0.5 * p.max_accel * 0.3 * dist_goal)) if self._staged else v_cap
            if self._staged and dist_goal < 0.3:
                v_des = 0.0
        else:
            # exit of a road segment: aim beyond it along the road, drive through
            tx, ty = gx + 10 * math.cos(gh), gy + 10 * math.sin(gh)
            v_des = p.max_speed

        # pure pursuit on the target point
        ld = max(LOOKAHEAD_MIN, LOOKAHEAD_GAIN * abs(v))
        alpha = wrap_angle(math.atan2(ty - y, tx - x) - h)
        dist_t = max(math.hypot(tx - x, ty - y), 1e-6)
        steer = math.atan2(2.0 * p.wheelbase * math.sin(alpha), max(ld, min(dist_t, ld * 2)))
        if abs(alpha) > math.pi / 2:
            # target behind: pure pursuit's sin(alpha) vanishes there; turn around at full lock, slowly
            steer = math.copysign(p.max_steer, alpha)
            v_des = min(v_des, 1.5)

        v_des = min(v_des, self._obstacle_speed_cap(ego, obs, p.width))
        throttle = SPEED_GAIN * (v_des - v)
        return Action(
            float(np.clip(throttle, -p.max_accel, p.max_accel)), float(np.clip(steer, -p.max_steer, p.max_steer))
        )

    @staticmethod
    def _obstacle_speed_cap(ego: np.ndarray, obs: Observation, width: float) -> float:
        """Largest speed that keeps the time headway to the nearest vehicle in the corridor ahead."""
        others = others_array(obs)
        if len(others) == 0:
            return math.inf
        h = ego[4]
        c, s = math.cos(h), math.sin(h)
        dx, dy = others[:, 0] - ego[0], others[:, 1] - ego[1]
        ahead = c * dx + s * dy
        lateral = -s * dx + c * dy
        half = (width + others[:, 6]) / 2 + 0.3
        gap = ahead - (obs.vehicle.length + others[:, 5]) / 2
        mask = (ahead > 0) & (np.abs(lateral) < half)
        if not mask.any():
            return math.inf
        g = float(gap[mask].min()) - STANDSTILL_GAP
        return max(0.0, g / TIME_HEADWAY)


@register("reference", "pure pursuit to the goal with corridor braking (no model)")
def _make(seed: int) -> Controller:
    return ReferenceController(seed)
