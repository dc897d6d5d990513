"""Gap acceptance on a road: wait before the path of a crossing vehicle until its gap is long enough.

The AV's path is the chord from its centre to the goal (a segment's exit), continued along the goal's
heading by its stopping distance plus its length (a segment's exit lies before the conflict it leads
into). A crossing vehicle moves at constant velocity along its heading, as :class:`~controllers.
preference.Scene` predicts it. Where its ray meets the AV's path, both occupy the conflict during an
interval: the other's at its speed, the AV's as if it sped up at full throttle from its speed now (the
soonest it could be there and gone). When the two intervals, each widened by :data:`SAFETY_GAP`, overlap
and the AV can still stop before the conflict, it yields: it brakes.
"""

from __future__ import annotations

import math

import numpy as np

from cosim.core.dynamics import VehicleParams

CROSSING = (math.radians(30.0), math.radians(150.0))
"""Another vehicle crosses when its heading differs from the AV's by more than the first, less than the
second [rad]: not following, not oncoming."""
MOVING = 0.5
"""Slower than this [m/s] a vehicle is stopped (giving way): it does not cross."""
SAFETY_GAP = 1.0
"""Time [s] the AV keeps between the other leaving the conflict and itself entering it (and back)."""
MARGIN = 0.5
"""Clearance [m] added on each side of both footprints in the conflict."""
LOOK_AHEAD = 8.0
"""Crossing vehicles reaching the conflict later than this [s] are not considered."""


def _time_to(s: float, v: float, a: float, v_max: float) -> float:
    """Time [s] to cover ``s`` [m] from speed ``v`` speeding up at ``a`` [m/s²] to at most ``v_max``."""
    if s <= 0:
        return 0.0
    v = min(max(v, 0.0), v_max)
    t_full = (v_max - v) / a
    s_full = v * t_full + 0.5 * a * t_full**2
    if s >= s_full:
        return t_full + (s - s_full) / v_max
    return (-v + math.sqrt(v * v + 2 * a * s)) / a


def must_yield(ego: np.ndarray, goal: np.ndarray, others: np.ndarray, mobile: np.ndarray | None,
               p: VehicleParams) -> tuple[int, float] | None:
    """The crossing vehicle the AV must wait for, as ``(row of others, its time to the conflict [s])``.

    ``ego`` ``[5]`` the AV's state, ``goal`` ``[3]`` its exit pose, ``others`` ``[n, 7]`` (x, y, vx, vy, h,
    length, width), ``mobile`` which of them may move. ``None`` when no crossing vehicle needs a wait.
    """
    if not len(others):
        return None
    x, y, h = float(ego[0]), float(ego[1]), float(ego[4])
    v = math.hypot(float(ego[2]), float(ego[3]))
    brake = v * v / (2 * p.max_accel)
    gx, gy, gh = (float(g) for g in goal[:3])
    ext = brake + p.length
    path = [(x, y), (gx, gy), (gx + ext * math.cos(gh), gy + ext * math.sin(gh))]
    best = None
    for j in range(len(others)):
        ox, oy, ovx, ovy, oh, ol, ow = (float(c) for c in others[j])
        vo = math.hypot(ovx, ovy)
        if (mobile is not None and not mobile[j]) or vo < MOVING:
            continue
        dh = abs(math.remainder(oh - h, 2 * math.pi))
        if not CROSSING[0] < dh < CROSSING[1]:
            continue
        ux, uy = ovx / vo, ovy / vo
        s0 = 0.0
        for (ax, ay), (bx, by) in zip(path[:-1], path[1:], strict=True):
            ex, ey = bx - ax, by - ay
            seg = math.hypot(ex, ey)
            den = ux * ey - uy * ex
            if seg < 1e-9 or abs(den) < 1e-9:
                s0 += seg
                continue
            # ox + r u = a + q e  (r along the other's ray [m], q in [0, 1] along the AV's piece)
            qx, qy = ax - ox, ay - oy
            r = (qx * ey - qy * ex) / den
            q = (qx * uy - qy * ux) / den
            if 0.0 <= q <= 1.0:
                s_av = s0 + q * seg
                sin_c = max(abs(den) / seg, 0.3)  # a shallow crossing takes longer to clear
                clr_av = p.length / 2 + (ow / 2 + MARGIN) / sin_c  # AV centre distance to clear the other's band
                clr_o = ol / 2 + (p.width / 2 + MARGIN) / sin_c
                o_in, o_out = (r - clr_o) / vo, (r + clr_o) / vo
                if o_out < 0 or o_in > LOOK_AHEAD:
                    break
                if s_av - clr_av < brake:  # cannot stop before it any more: committed
                    break
                av_in = _time_to(s_av - clr_av, v, p.max_accel, p.max_speed)
                av_out = _time_to(s_av + clr_av, v, p.max_accel, p.max_speed)
                if av_in < o_out + SAFETY_GAP and o_in < av_out + SAFETY_GAP:
                    t = max(o_in, 0.0)
                    if best is None or t < best[1]:
                        best = (j, t)
                break
            s0 += seg
    return best
