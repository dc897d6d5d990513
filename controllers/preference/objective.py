"""The reward R and the surprise −log C_β (paper eq. 29–31) of predicted states, and the parking test.

``-log C_β(S) = -β R(S) + c`` with the reward of eq. 30 made bounded and physical::

    R(S_τ, a_τ) = - λ_goal    · d_goal(S_τ)                       funnel distance to the goal [m]
                  - λ_heading · e_h(S_τ) · exp(-d / r_heading)    heading error to the spot axis (or its direction)
                  - λ_speed   · |v_τ| · exp(-d / r_speed)         come to rest in a spot
                  - λ_lot     · max(0, |v_τ| - v_lot)²             the lot's speed limit
                  - λ_over    · max(0, |v_τ| - min(v_c, v_κ))²      exits: cruise speed, and the curve's
                                                                  v_κ = sqrt(a_lat / |κ_τ|)
                  - λ_safety  · Σ_o φ(c_o(S_τ) - κ σ_pos)         clearance to other vehicles (roads: less
                                                                  the gap kept at the relative speed)
                  - λ_safety  · φ(c_b(S_τ) - κ σ_pos)             clearance to the boundary
                  - λ_collide · [min clearance < 0]               overlap or leaving the area (lots;
                                                                  roads: λ_collide · P(overlap) over
                                                                  the others' uncertainty)
                  - λ_inf     · [nominal gap to a parked car or the boundary < 0.1 m]  (spots)
                  - λ_smooth  · ‖(a_τ - a_{τ-1}) / a_range‖²       action smoothness

with ``d = sqrt(u² + (k w)²)`` in the spot's frame (a funnel along the spot's axis), heading and speed
terms that only matter near the goal, and the hinge
``φ(c) = max(0, 1 - c / margin)²`` (zero beyond ``margin``, 1 at contact). Clearances ``c`` are
separating-axis gaps between the rectangles (exact overlap test, conservative distance), and the
signed distance of the ego's rectangle to the boundary polygon. The paper's
``+λ_safety Σ‖S' - S^v‖`` rewards being far from everyone without bound; a hinge keeps the safety term
local. The curve's speed ``v_κ`` keeps the lateral acceleration ``v² |κ|`` within ``a_lat`` (:func:`curve_speed`),
with ``κ_τ`` the rollout's heading change over its distance in step ``τ`` (the first step's that of the
second). Past an exit whose way on turns (``Scene.way_turns``) progress counts along the walls and the
exit's lateral and heading terms stop. docs/controllers.md gives the reasons.

Everything runs over ``[B, T]`` candidate rollouts at once, in a compiled loop (numba) that makes the numpy
version's operations in its order (``tests/test_compiled.py``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controllers.kernels import numpy_sum, rollouts, row, rows
from controllers.preference.clearance import boundary_clearance, clearances, within_reach
from controllers.preference.config import PreferenceConfig
from controllers.preference.geometry import chain_table, frame_one, road_frame
from controllers.preference.heading import Heading
from controllers.preference.scene import Scene
from cosim.core.dynamics import VehicleParams, speed
from networks.geometry import PARK_HEADING_TOL, PARK_POSITION_TOL, PARK_SPEED_TOL, goal_errors


def reward(
    states: np.ndarray,
    actions: np.ndarray,
    prev_action: np.ndarray,
    scene: Scene,
    cfg: PreferenceConfig,
    pos_std: np.ndarray | float = 0.0,
    heading: Heading | None = None,
) -> np.ndarray:
    """Reward R (eq. 30) of every step of every rollout: ``[..., T]``.

    Args:
        states: ``[..., T, 5]`` predicted states S_1..S_T (means).
        actions: ``[..., T, 2]`` the actions a_0..a_{T-1} that led to them.
        prev_action: ``[2]`` the action applied at the previous step (a_{-1}).
        scene: the decision's :class:`Scene`.
        cfg: weights.
        pos_std: predicted position std ``[..., T]`` [m]; clearances shrink by ``kappa * pos_std``.
        heading: the states' :class:`Heading` (computed here if not given).
    """
    heading = Heading.of(states) if heading is None else heading
    shrink = cfg.kappa * np.asarray(pos_std)
    growth = cfg.other_growth if scene.spot else cfg.exit_other_growth
    T = states.shape[-2]
    lead = states.shape[:-1]
    mob = np.ones(len(scene.others), dtype=bool) if scene.mobile is None else scene.mobile
    if len(scene.others):
        # only the others a rollout may come within the penalty's reach of (the rest add exactly 0)
        poses = scene.other_poses(T)
        reach = cfg.margin + growth * T * scene.dt + float(np.max(shrink))
        if not scene.spot and scene.walls is not None:  # and the gap kept at the largest relative speed
            reach += cfg.pass_gap_time * (float(np.max(np.abs(heading.speed), initial=0.0))
                                          + float(np.max(np.hypot(scene.others[:, 2], scene.others[:, 3]))))
        near = within_reach(states, scene, poses, reach)
        c_raw = clearances(states, scene.others[near], scene.params, tuple(q[:, near] for q in poses), heading)
        mob = mob[near]
        # their velocities by then (the poses' differences: constant velocity, a plan, a held follower alike)
        ovel = other_velocities(scene.others[near, :2], poses[0][:, near], poses[1][:, near], scene.dt)
    else:
        c_raw = np.full((*states.shape[:-1], 0), np.inf)
        ovel = np.zeros((T, 0, 2))
    grow = growth * np.arange(1, T + 1)[:, None] * scene.dt * mob  # [T, n]: the others' spread by then
    kp = passing_gaps(scene, near if len(scene.others) else np.zeros(0, dtype=bool), cfg.pass_gap_time)
    c_b_raw = boundary_clearance(states, scene, heading)
    p = scene.params
    gx, gy, gh = (float(g) for g in scene.goal)
    weights = np.array([
        cfg.goal, cfg.heading, cfg.heading_radius, cfg.speed, cfg.speed_radius, cfg.lot_overspeed, cfg.lot_speed,
        cfg.lateral, cfg.progress, cfg.exit_lateral, cfg.exit_lateral_radius, cfg.overspeed,
        min(p.max_speed, cfg.cruise_speed), cfg.margin, cfg.boundary_margin, cfg.safety, cfg.infeasible,
        cfg.infeasible_gap, cfg.collide, cfg.smooth, p.max_accel, p.max_steer, gx, gy, gh, np.cos(gh), np.sin(gh),
        float(scene.directed), lateral_accel(p), float(scene.way_turns and scene.walls is not None),
    ], dtype=float)
    walls = scene.walls if scene.way_turns and scene.walls is not None else (np.zeros((0, 2)),) * 4
    lt, rt = (chain_table(*(np.ascontiguousarray(w, dtype=float) for w in pair)) for pair in (walls[:2], walls[2:]))
    n = c_raw.shape[-1]
    out = np.empty(lead)
    prev = rows(prev_action, np.shape(prev_action))  # one [1, 2] for all rollouts, or one per rollout
    _reward_rows(
        rollouts(states), rows(actions, actions.shape).reshape(-1, T, 2),
        *(rows(q, lead) for q in (heading.speed, shrink, c_b_raw)),
        prev, np.ascontiguousarray(c_raw).reshape(math.prod(lead[:-1]), T, n),
        rows(grow, (T, n)), ovel, kp, np.ascontiguousarray(mob, dtype=np.bool_),
        scene.spot, bool(cfg.infeasible), growth > 0, weights, lt, rt, out.reshape(-1, T),
    )
    return out


def passing_gaps(scene: Scene, near: np.ndarray, gap_time: float) -> np.ndarray:
    """``[n]`` per other vehicle of ``scene.others[near]``: the gap kept to it per m/s of relative speed [s].

    ``gap_time`` (``PreferenceConfig.pass_gap_time``) for a vehicle whose centre is on the AV's road (a
    road's walls: inside them), 0 elsewhere: in a lot, and for one that drives in the other half of the
    road (the AV's segment is its own half; each keeps to its half, SUMO's humans pass at the line).
    """
    o = scene.others[near]
    if scene.spot or scene.walls is None or not len(o) or gap_time <= 0:
        return np.zeros(len(o))
    lat, half = road_frame(o[:, 0], o[:, 1], scene)[4:]
    return np.where(np.abs(lat) < half, float(gap_time), 0.0)


def other_velocities(now: np.ndarray, x: np.ndarray, y: np.ndarray, dt: float) -> np.ndarray:
    """``[T, n, 2]``: the others' velocities over each step, from their centres ``now`` ``[n, 2]`` through ``x, y``."""
    px = np.concatenate([now[None, :, 0], x], 0)
    py = np.concatenate([now[None, :, 1], y], 0)
    return np.ascontiguousarray(np.stack([np.diff(px, axis=0), np.diff(py, axis=0)], -1) / dt)


def lateral_accel(p: VehicleParams) -> float:
    """``a_lat``, the most sideways acceleration [m/s²] a rollout may ask of the tyres: ``p.max_accel``.

    The bicycle model turns at any speed; real tyres give one grip in every direction (a friction circle),
    and the throttle bound is that grip along the road. SUMO's netconvert limits the speed through a
    junction's turns by a similar bound (``junctions.limit-turn-speed``, 5.5 m/s²).
    """
    return float(p.max_accel)


@njit(cache=True)
def curve_speed(dh, ds, a_lat, v_cap):  # pragma: no cover
    """The speed [m/s] at which a path that turns by ``dh`` [rad] over ``ds`` [m] has lateral acceleration ``a_lat``.

    ``v² |κ| = a_lat`` with ``κ = dh / ds``: ``sqrt(a_lat ds / |dh|)``, at most ``v_cap`` (straight: ``v_cap``).
    """
    dh = abs(dh)
    if dh * v_cap * v_cap <= a_lat * ds:
        return v_cap
    return math.sqrt(a_lat * ds / dh)


_PHI_ZERO = -10.0
"""Below it :func:`_normal_cdf_one` is exactly 0.0: ``poly · exp(-x²/2) < 2e-22`` rounds ``1 - it`` to 1.0."""


@njit(cache=True)
def _normal_cdf_one(x):  # pragma: no cover
    """Standard normal CDF Φ(x) of one number (Abramowitz & Stegun 7.1.26 for erf: |error| < 1.5e-7)."""
    z = abs(x) / math.sqrt(2.0)
    t = 1.0 / (1.0 + 0.3275911 * z)
    poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))))
    erf = 1.0 - poly * math.exp(-z * z)
    sign = 1.0 if x > 0 else (-1.0 if x < 0 else (0.0 if x == 0 else x))
    return 0.5 * (1.0 + sign * erf)


@njit(cache=True)
def _reward_rows(st, act, v, shrink, c_b_raw, prev, c_raw, grow, ovel, kp, mob, spot, infeasible, grows, w,
                 lt, rt, out):  # pragma: no cover
    """:func:`reward` of rollouts ``[B, T]`` from their clearances (``c_raw`` ``[B, T, n]``), compiled.

    The terms of the module docstring in the numpy version's operations and order, so ``R`` is its to the
    bit (``tests/test_compiled.py``); ``w`` holds the weights in the order :func:`reward` lists them.
    """
    (goal, k_head, r_head, k_speed, r_speed, k_lot, v_lot, lateral, progress, k_exit, r_exit, k_over, v_c,
     margin, b_margin, safety, k_inf, inf_gap, collide, smooth, max_a, max_s, gx, gy, gh, cg, sg, directed,
     a_lat, way) = w
    n = c_raw.shape[2]
    hinge, pass_gap = np.empty(n), np.empty(n)
    for b in range(st.shape[0]):
        pb = row(prev, b)
        hit_so_far = 0.0
        along = np.nan  # past the exit on a turning way: the progress along it [m]
        for t in range(st.shape[1]):
            dx, dy = st[b, t, 0] - gx, st[b, t, 1] - gy
            dh = (st[b, t, 4] - gh + math.pi) % (2 * math.pi) - math.pi
            vb = abs(v[b, t])
            if spot:
                d = math.hypot(cg * dx + sg * dy, lateral * (cg * dy - sg * dx))
                e_h = abs(math.sin(dh))
                if directed and abs(dh) > 0.5 * math.pi:  # the wrong way round: 1 at 90°, 2 at 180°
                    e_h = 2.0 - e_h
                r = -goal * d - k_head * e_h * math.exp(-d / r_head)
                r = r - k_speed * vb * math.exp(-d / r_speed)
                over = max(0.0, vb - v_lot)
                r = r - k_lot * (over * over)
            else:  # a segment's exit: progress through it at cruise speed, toward the free place near it
                e_h = 0.5 * (1.0 - math.cos(dh))
                u, lat = cg * dx + sg * dy, cg * dy - sg * dx
                near = math.exp(-abs(u) / r_exit)
                v_lim = v_c
                k = t if t > 0 else 1  # the step's turn (the first step's: the second's)
                if k < st.shape[1]:
                    turn = (st[b, k, 4] - st[b, k - 1, 4] + math.pi) % (2 * math.pi) - math.pi
                    v_lim = curve_speed(turn, math.hypot(st[b, k, 0] - st[b, k - 1, 0],
                                                         st[b, k, 1] - st[b, k - 1, 1]), a_lat, v_c)
                over = max(0.0, vb - v_lim)
                if way > 0 and u > 0:  # past the exit where the way on turns: progress along the walls
                    if along != along:  # the first state past the line: its distance past it
                        along = u
                    else:  # then the step's move along the road's direction there
                        cx, cy, nx, ny, _, _ = frame_one(st[b, t, 0], st[b, t, 1], lt, rt)
                        along += (st[b, t, 0] - st[b, t - 1, 0]) * ny - (st[b, t, 1] - st[b, t - 1, 1]) * nx
                    r = progress * along - k_over * (over * over)
                else:
                    r = progress * u - k_exit * abs(lat) * near - k_head * e_h * math.exp(-abs(u) / r_head) \
                        - k_over * (over * over)
            sh = shrink[b, t]
            cb_raw = c_b_raw[b, t]
            c_b = cb_raw - sh
            if spot and infeasible:
                static = cb_raw
                for j in range(n):
                    if not mob[j]:
                        static = min(static, c_raw[b, t, j])
                r = r - k_inf * (1.0 if static < inf_gap else 0.0)
            worst = c_b
            for j in range(n):
                c_j = c_raw[b, t, j]
                if kp[j] > 0:  # in the AV's road: the gap kept in passing grows with the relative speed
                    c_j = c_j - kp[j] * math.hypot(st[b, t, 2] - ovel[t, j, 0], st[b, t, 3] - ovel[t, j, 1])
                pass_gap[j] = c_j
                c_v = c_j - sh
                if grows:
                    c_v = c_v - grow[t, j]
                q = max(0.0, 1.0 - c_v / margin)
                hinge[j] = q * q
                worst = min(worst, c_v)
            if n:
                r = r - safety * numpy_sum(hinge, n)
            q = max(0.0, 1.0 - c_b / b_margin)
            r = r - safety * (q * q)
            if spot:
                hit = 1.0 if worst < 0 else 0.0
            else:
                # a road: the expected collision cost over the other road users' uncertainty, collide ·
                # P(overlap) with P = Φ(-c / growth·t) for vehicles that move, c less the kept gap (the
                # nominal overlap for the rest and for the edge). The AV's own predicted spread is open
                # loop — it re-plans every control period — and stays in the soft safety margins. At road
                # speeds the margins are as wide as the room to evade: a thresholded ``worst < 0`` counts
                # swerving and braking as the same collision as driving on, and the AV's own spread in P
                # makes narrow passages cost more than standing (docs/controllers.md). A 0.2 s step is ~3 m:
                # a rollout may pass through a car in a step or two, so a collision is absorbing (it counts
                # at every later step too).
                p_hit = 1.0 if cb_raw < 0 else 0.0
                for j in range(n):
                    x = -pass_gap[j] / max(grow[t, j], 1e-6)
                    if not x < _PHI_ZERO:  # below it Φ(x) is 0.0 exactly: max(p_hit, 0.0) is p_hit
                        p_hit = max(p_hit, _normal_cdf_one(x))
                hit_so_far = max(hit_so_far, p_hit)
                hit = hit_so_far
            r = r - collide * hit
            a0 = prev[pb, 0] if t == 0 else act[b, t - 1, 0]
            a1 = prev[pb, 1] if t == 0 else act[b, t - 1, 1]
            d0, d1 = (act[b, t, 0] - a0) / max_a, (act[b, t, 1] - a1) / max_s
            out[b, t] = r - smooth * (d0 * d0 + d1 * d1)


def surprise(
    states: np.ndarray,
    actions: np.ndarray,
    prev_action: np.ndarray,
    scene: Scene,
    cfg: PreferenceConfig,
    pos_std: np.ndarray | float = 0.0,
    heading: Heading | None = None,
) -> np.ndarray:
    """``-log C_β(S_τ)`` up to the constant c(β) (eq. 29): ``-β R``, ``[..., T]``."""
    return -cfg.beta * reward(states, actions, prev_action, scene, cfg, pos_std, heading)


def in_spot(
    state: np.ndarray,
    goal: np.ndarray,
    pos_tol: float = PARK_POSITION_TOL,
    heading_tol_deg: float = math.degrees(PARK_HEADING_TOL),
    speed_tol: float = PARK_SPEED_TOL,
    direction: str = "either",
) -> bool:
    """The simulator's success test (:func:`networks.geometry.parked`), with tolerances a controller may tighten.

    ``direction``: ``either`` way along the axis, ``forward`` (heading ``goal[2]``) or ``reverse`` (tail-in).
    """
    s = np.asarray(state, dtype=float)
    d, e = goal_errors(s[0], s[1], s[4], tuple(goal), direction == "either", direction)
    return d <= pos_tol and math.degrees(e) <= heading_tol_deg and abs(float(speed(s))) <= speed_tol


HOLD_TOL = (0.5, 10.0, 0.3)
"""Tighter than the success test (position [m], heading [deg], speed [m/s]): a controller holds the AV
at rest once inside these, and keeps adjusting while it is merely inside the success tolerances."""
