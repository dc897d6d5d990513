"""Preference over states, C_β (paper eq. 29–31), shared by the AIF and MPC controllers.

``-log C_β(S) = -β R(S) + c`` with the reward of eq. 30 made bounded and physical::

    R(S_τ, a_τ) = - λ_goal    · d_goal(S_τ)                       funnel distance to the goal [m]
                  - λ_heading · e_h(S_τ) · exp(-d / r_heading)    heading error to the spot axis (either way)
                  - λ_speed   · |v_τ| · exp(-d / r_speed)         come to rest in a spot
                  - λ_lot     · max(0, |v_τ| - v_lot)²             the lot's speed limit
                  - λ_safety  · Σ_o φ(c_o(S_τ) - κ σ_pos)         clearance to other vehicles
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
local. docs/controllers.md lists every choice.

Everything runs over ``[B, T]`` candidate rollouts at once — numpy around compiled loops (numba) that make
the numpy version's operations in its order (``tests/test_compiled.py``); no shapely in the hot path.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from controllers.base import others_array, params_of
from cosim.core.bus import Observation, Vehicle
from cosim.core.dynamics import VehicleParams, speed, wrap_angle
from networks.geometry import PARK_HEADING_TOL, PARK_POSITION_TOL, PARK_SPEED_TOL, goal_errors


@dataclass(frozen=True)
class PreferenceConfig:
    """Weights of the reward R (eq. 30) and the inverse temperature β (eq. 29)."""

    beta: float = 1.0
    """Inverse temperature β of C_β ∝ exp(β R) [-]."""
    goal: float = 1.0
    """λ_goal: weight of the distance to the goal position [1/m]."""
    heading: float = 6.0
    """λ_heading: weight of the heading error (|sin Δh| for spots, (1 - cos Δh)/2 for exits) [-]."""
    speed: float = 1.0
    """λ_speed: weight of the speed near a spot (park at rest) [s/m]."""
    heading_radius: float = 5.0
    """r_heading: the heading term fades in as exp(-d / r_heading) near the goal [m]."""
    speed_radius: float = 1.5
    """r_speed: the speed term fades in as exp(-d / r_speed) near a spot [m]."""
    lateral: float = 3.0
    """k: a spot's distance is ``sqrt(u² + (k w)²)`` in the spot frame (u along the axis, w across), a
    funnel that makes the AV line up with the spot before it drives in [-]."""
    safety: float = 6.0
    """λ_safety: weight of the clearance hinge φ, per obstacle [-]."""
    margin: float = 0.6
    """Clearance below which the safety hinge starts [m]."""
    boundary_margin: float = 0.35
    """Clearance to the boundary below which its hinge starts [m] (spots touch the wall)."""
    collide: float = 60.0
    """λ_collide: penalty of a state that overlaps a vehicle or leaves the area [-]."""
    infeasible: float = 1000.0
    """Spots only: penalty of a state whose footprint, as predicted (no uncertainty shrink), overlaps a
    parked car or leaves the lot [-]. Those obstacles are where they are; the soft ``collide`` also counts
    conflicts that only the uncertainty margins predict, and when every candidate has some of those
    (near a wall, with another AV coming) it no longer ranks driving through a parked car below waiting
    (parking-10x6 seed 4, docs/controllers.md)."""
    smooth: float = 0.2
    """λ_smooth: weight of the squared action change, actions scaled by their half-range [-]."""
    kappa: float = 1.0
    """κ: clearances shrink by κ predicted position std (chance-constraint style) [-]."""
    other_growth: float = 0.3
    """Clearances to vehicles that may move (humans, other AVs) shrink by this times the look-ahead time
    [m/s]: constant-velocity extrapolation is the mean, not a promise; without it two AVs that each
    predict the other to hold its speed plan to pass in the same gap (measured: 2 of 5 episodes of
    parking-6x4 collided)."""
    max_others: int = 8
    """Only the nearest this many other vehicles count (bounded cost per decision)."""
    progress: float = 0.2
    """Exits only: λ_progress, reward per metre of progress ``u`` along the exit's heading (it keeps
    growing past the exit: the next segment's exit is further on) [1/m]. At 1.0 the progress lost by
    braking from 14 m/s (≈ 1100 over the horizon) outweighed a predicted collision: the AV drove into an
    oncoming car that had stopped across its path (unmarked-two-way, seed 2)."""
    cruise_speed: float = 13.89
    """Exits only: cap of the cruise speed ``v_c = min(vehicle.max_speed, cruise_speed)`` [m/s] (the
    built-in roads' 50 km/h limit)."""
    overspeed: float = 4.0
    """Exits only: λ_over, weight of ``max(0, |v| - v_c)²`` [s²/m²] (in a lot: ``lot_overspeed``)."""
    lot_overspeed: float = 20.0
    """Spots only: λ_lot, weight of ``max(0, |v| - lot_speed)²`` [s²/m²] (4, the road's weight, let the AVs
    drive 3.5–4 m/s: the distance gained outweighed it)."""
    infeasible_gap: float = 0.1
    """Spots only: a predicted gap to a parked car or the boundary below this counts as infeasible [m]
    (the 0.2 s planning step moves the car up to 0.7 m between checks; a corner can dip in between)."""
    lot_speed: float = 3.0
    """Spots only: the lot's speed limit, forward or reverse [m/s] (≈ 10 km/h). Without it the AVs crossed
    the aisle at up to 5.7 m/s forward and 5 m/s in reverse, and 17 of the 23 contacts in 200 episodes
    happened above 3 m/s (docs/controllers.md)."""
    exit_lateral: float = 0.3
    """Exits only: weight of the lateral distance to the free goal on the exit edge, faded in as
    ``exp(-|u| / exit_lateral_radius)`` [1/m]."""
    exit_lateral_radius: float = 20.0
    """Exits only: fade radius of the lateral term [m]."""
    exit_other_growth: float = 0.1
    """Exits only: ``other_growth`` on a road [m/s]. Traffic there moves along the road: 0.3 m/s made the
    AV brake from 12 to 3.5 m/s whenever a human overtook it with a 1.2 m gap (unmarked-two-way)."""

    def __post_init__(self) -> None:
        for name in (
            "beta",
            "heading_radius",
            "speed_radius",
            "lateral",
            "margin",
            "boundary_margin",
            "cruise_speed",
            "lot_speed",
            "exit_lateral_radius",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"PreferenceConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in (
            "goal",
            "heading",
            "speed",
            "safety",
            "collide",
            "infeasible",
            "infeasible_gap",
            "lot_overspeed",
            "smooth",
            "kappa",
            "other_growth",
            "progress",
            "overspeed",
            "exit_lateral",
            "exit_other_growth",
        ):
            if not getattr(self, name) >= 0:
                raise ValueError(f"PreferenceConfig.{name} must be >= 0, got {getattr(self, name)!r}")


# Sample points of a unit rectangle (corners, then centre) in (along, across) half-extent units.
_RECT_POINTS = np.array([(1.0, -1.0), (1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (0.0, 0.0)])


@dataclass(frozen=True)
class Scene:
    """What the reward needs from one observation, as arrays (built once per decision)."""

    goal: np.ndarray
    """Goal pose ``[x, y, h]``."""
    spot: bool
    """``True`` for a parking spot (axis either way, stop there), ``False`` for a segment exit."""
    params: VehicleParams
    """The AV's parameters (footprint, action bounds)."""
    dt: float
    """Step length [s]."""
    others: np.ndarray
    """Other vehicles ``[n, 7]``: x, y, vx, vy, h, length, width (the nearest ``max_others``)."""
    edges_a: np.ndarray
    """Boundary edge start points ``[m, 2]``, counter-clockwise."""
    edges_b: np.ndarray
    """Boundary edge end points ``[m, 2]``."""
    convex: bool
    """Whether the boundary polygon is convex (then a signed distance is a min over edge lines)."""
    mobile: np.ndarray | None = None
    """``[n]`` bool: the other vehicle may move (not a parked car); its clearance margin grows with the
    look-ahead time (``PreferenceConfig.other_growth``). ``None``: every other vehicle."""
    plans: tuple[tuple[np.ndarray, np.ndarray] | None, ...] = ()
    """Per other vehicle (aligned with ``others``): its intended path as sent by its controller — times
    relative to now ``[m]`` [s] and centre poses ``[m, 3]`` (x, y, h, headings unwrapped) — or ``None``
    (then it is extrapolated at constant velocity). Empty: none has a plan."""
    walls: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
    """Exits only: the segment's side walls as edge start/end points, ``(left_a, left_b, right_a,
    right_b)``, counter-clockwise (inside on the left of each edge). The entry and exit edges are open
    (:func:`road_walls`): a segment is a lot whose far side is the way on."""

    @classmethod
    def from_observation(cls, obs: Observation, max_others: int = 8, dt: float | None = None,
                         goal: np.ndarray | None = None) -> Scene:
        """Build the scene of ``obs``: goal, neighbours (nearest first; on a road :func:`followers` held), edges.

        ``dt`` and ``goal`` replace the observation's (a planning step, a staging pose).
        """
        p = params_of(obs)
        others = others_array(obs)
        mobile = np.array([o.kind != "parked" for o in obs.others], dtype=bool)
        plans: tuple = ()
        if len(others):
            d = np.hypot(others[:, 0] - obs.ego[0], others[:, 1] - obs.ego[1])
            # on a road a follower keeps its gap: held where it is (braking does not run it over, reversing does)
            held = followers(obs.ego, others, p) if obs.goal_kind == "exit" else None
            if held is not None:
                others[held, 2:4] = 0.0
            order = np.argsort(d)[:max_others]
            others, mobile = others[order], mobile[order]
            if any(o.plan for o in obs.others):
                # an AV with a plan counts twice: along its plan, and at constant velocity (it may replan,
                # as this AV does every step); the penalty is the sum, a collision either one
                tracks = [None if held is not None and held[j] else _plan_track(obs.others[j], obs.t)
                          for j in order.tolist()]
                twice = [i for i, tr in enumerate(tracks) if tr is not None]
                plans = tuple(tracks) + (None,) * len(twice)
                others, mobile = np.concatenate([others, others[twice]]), np.concatenate([mobile, mobile[twice]])
        bnd = tuple(map(tuple, obs.boundary))
        a, b, convex = _boundary(bnd)
        walls = _walls(bnd, tuple(obs.goal)) if obs.goal_kind == "exit" else None
        goal = np.asarray(obs.goal if goal is None else goal, dtype=float)
        dt = float(obs.dt if dt is None else dt)
        return cls(goal, obs.goal_kind == "spot", p, dt, others, a, b, convex, mobile, plans, walls)

    def other_poses(self, T: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The others' centres and headings at ``τ dt``, τ = 1..T: ``x, y, h``, each ``[T, n]``.

        At constant velocity (heading held), or along the vehicle's plan where it sent one: from its
        observed pose now through the plan's poses, linear in between, held after the plan's end.
        """
        o = self.others
        x, y, h = (np.empty((T, len(o))) for _ in range(3))
        dt = float(self.dt)
        _constant_velocity(rows(o, o.shape), dt, x, y, h)
        for j, pl in enumerate(self.plans):
            if pl is not None:
                _along_plan(dt, *pl, x, y, h, j)
        return x, y, h


@njit(cache=True)
def _constant_velocity(o, dt, x, y, h):  # pragma: no cover
    """:meth:`Scene.other_poses` at constant velocity, compiled: ``o`` ``[n, 7]`` at ``τ dt`` into ``[T, n]``."""
    for t in range(x.shape[0]):
        tau = (t + 1) * dt
        for j in range(o.shape[0]):
            x[t, j] = o[j, 0] + o[j, 2] * tau
            y[t, j] = o[j, 1] + o[j, 3] * tau
            h[t, j] = o[j, 4]


@njit(cache=True)
def _along_plan(dt, ts, poses, x, y, h, j):  # pragma: no cover
    """Column ``j`` of :meth:`Scene.other_poses` along a plan ``(ts [m], poses [m, 3])``: ``np.interp`` at ``τ dt``."""
    for t in range(x.shape[0]):
        tau = (t + 1) * dt
        x[t, j] = _interp(tau, ts, poses[:, 0])
        y[t, j] = _interp(tau, ts, poses[:, 1])
        h[t, j] = _interp(tau, ts, poses[:, 2])


@njit(cache=True)
def _interp(v, xp, fp):  # pragma: no cover
    """``np.interp(v, xp, fp)`` of one number, non-decreasing ``xp``: numpy's cases and operations (bit for bit)."""
    m = xp.shape[0]
    if m == 1:
        return fp[0]
    if math.isnan(v):
        return v
    if v < xp[0]:
        return fp[0]
    if v > xp[m - 1]:
        return fp[m - 1]
    j = 0
    while j + 1 < m and xp[j + 1] <= v:
        j += 1
    if j == m - 1 or xp[j] == v:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    res = slope * (v - xp[j]) + fp[j]
    if math.isnan(res):
        res = slope * (v - xp[j + 1]) + fp[j + 1]
        if math.isnan(res) and fp[j] == fp[j + 1]:
            res = fp[j]
    return res


FOLLOWER_HEADING = math.radians(30.0)
"""A vehicle behind the AV heading within this of the AV's heading counts as following it (:func:`followers`)."""


def followers(ego: np.ndarray, others: np.ndarray, p: VehicleParams) -> np.ndarray:
    """``[n]`` bool: the other vehicle follows the AV — wholly behind it, heading its way, in its corridor.

    Behind: its centre more than the two half lengths behind the AV's along the AV's heading. Its way:
    headings within :data:`FOLLOWER_HEADING`. In the corridor: the lateral offset of the centres below the
    two half widths (the two overlap side by side). On a road the follower keeps the gap (the rear vehicle's
    duty in traffic law, and the rule of responsibility-sensitive safety), so :class:`Scene` holds it where
    it is: extrapolated at constant velocity it "ran into" every candidate that brakes, and braking for an
    obstacle ahead scored worse than driving into it (unmarked-two-way, 1200 veh/h, 3 AVs, seed 1:
    docs/controllers.md); left out altogether, nothing stopped the AV reversing into it. A vehicle behind in
    another corridor moves as predicted: the AV must not cut in front of it.
    """
    if not len(others):
        return np.zeros(0, dtype=bool)
    c, s = math.cos(ego[4]), math.sin(ego[4])
    dx, dy = others[:, 0] - ego[0], others[:, 1] - ego[1]
    u, w = c * dx + s * dy, c * dy - s * dx
    behind = u < -(p.length + others[:, 5]) / 2
    same_way = np.cos(others[:, 4] - ego[4]) > math.cos(FOLLOWER_HEADING)
    corridor = np.abs(w) < (p.width + others[:, 6]) / 2
    return behind & same_way & corridor


def _plan_track(v: Vehicle, now: float) -> tuple[np.ndarray, np.ndarray] | None:
    """``(times [m], poses [m, 3])`` from ``v``'s pose now through the future poses of its plan, or ``None``."""
    if not v.plan:
        return None
    ts, poses = _track(np.asarray(v.plan, dtype=float).reshape(-1, 3), float(v.plan_t0 - now), float(v.plan_dt),
                       float(v.x), float(v.y), float(v.h))
    return None if len(ts) == 1 else (ts, poses)


@njit(cache=True)
def _track(plan, t_first, plan_dt, x, y, h):  # pragma: no cover
    """:func:`_plan_track`'s arrays, compiled: the pose now at time 0, then the plan's poses still ahead.

    The plan's pose ``i`` is at ``t_first + plan_dt · i`` [s] from now; headings unwrapped (:func:`_unwrap`).
    """
    n = 0
    for i in range(plan.shape[0]):
        if t_first + plan_dt * i > 1e-9:
            n += 1
    ts, poses = np.empty(n + 1), np.empty((n + 1, 3))
    ts[0], poses[0, 0], poses[0, 1], poses[0, 2] = 0.0, x, y, h
    k = 1
    for i in range(plan.shape[0]):
        t = t_first + plan_dt * i
        if t > 1e-9:
            ts[k], poses[k, 0], poses[k, 1], poses[k, 2] = t, plan[i, 0], plan[i, 1], plan[i, 2]
            k += 1
    poses[:, 2] = _unwrap(poses[:, 2].copy())
    return ts, poses


@njit(cache=True)
def _unwrap(p):  # pragma: no cover
    """``np.unwrap`` of angles ``p`` ``[m]`` [rad], compiled: its operations in its order (bit for bit)."""
    out = p.copy()
    corr = 0.0
    for i in range(1, len(p)):
        dd = p[i] - p[i - 1]
        ddmod = (dd - -math.pi) % (2 * math.pi) + -math.pi
        if ddmod == -math.pi and dd > 0:
            ddmod = math.pi
        fix = 0.0 if abs(dd) < math.pi else ddmod - dd
        corr = fix if i == 1 else corr + fix
        out[i] = p[i] + corr
    return out


@functools.lru_cache(maxsize=16)
def _boundary(boundary: tuple) -> tuple[np.ndarray, np.ndarray, bool]:
    """:func:`boundary_edges` of an observation's boundary, cached: it is the same decision after decision."""
    a, b, convex = boundary_edges(np.asarray(boundary, dtype=float).reshape(-1, 2))
    a.flags.writeable = b.flags.writeable = False
    return a, b, convex


@functools.lru_cache(maxsize=16)
def _walls(boundary: tuple, goal: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`road_walls` of an exit's segment, cached like :func:`_boundary`."""
    a, b, _ = _boundary(boundary)
    walls = road_walls(a, b, np.asarray(goal, dtype=float))
    if walls is not None:
        for w in walls:
            w.flags.writeable = False
    return walls


def road_walls(
    a: np.ndarray, b: np.ndarray, goal: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Split a road's lot (CCW edges ``a → b``) into its left and right walls, both ends left open.

    The lot is a band along the road: the current segment, or the segment joined with the next one
    (then the goal's exit line crosses it inside). The line through the goal across its heading meets
    the right wall and the left wall (the nearest crossings on either side; when the goal lies on an
    edge, that edge is the far end). Walking counter-clockwise from the right crossing to the left one
    passes the far end, from the left to the right one the near end (the entry); each end is the edge
    half-way along its walk (exact when both walls are equally long, right while they differ by less
    than the end's width). Counter-clockwise, the edges after the far end are the left wall (traversed
    backwards), those after the entry the right wall. ``None`` when the polygon is not such a band.
    """
    m = len(a)
    if m < 4:
        return None
    e = b - a
    elen = np.hypot(e[:, 0], e[:, 1])
    gx, gy, gh = float(goal[0]), float(goal[1]), float(goal[2])
    nx, ny = -math.sin(gh), math.cos(gh)  # the goal's left
    # crossings goal + s n = a + t e: s along the normal, t along the edge
    den = e[:, 0] * ny - e[:, 1] * nx
    ok = np.abs(den) > 1e-12
    safe = np.where(ok, den, 1.0)
    qx, qy = a[:, 0] - gx, a[:, 1] - gy
    t = (qy * nx - qx * ny) / safe
    sn = (e[:, 0] * qy - e[:, 1] * qx) / safe
    hit = ok & (t >= -1e-9) & (t <= 1 + 1e-9)
    tt = np.clip(((gx - a[:, 0]) * e[:, 0] + (gy - a[:, 1]) * e[:, 1]) / np.maximum(elen**2, 1e-12), 0, 1)
    on = np.hypot(a[:, 0] + tt * e[:, 0] - gx, a[:, 1] + tt * e[:, 1] - gy)
    pos = np.concatenate([[0.0], np.cumsum(elen)])  # perimeter position of each edge's start
    total = float(pos[-1])

    def mid_edge(p0: float, p1: float) -> int:
        """The edge at the middle of the counter-clockwise walk from perimeter position p0 to p1."""
        span = (p1 - p0) % total
        mid = (p0 + 0.5 * span) % total
        return int(min(np.searchsorted(pos, mid, side="right") - 1, m - 1))

    if on.min() < 1e-6:  # the goal on an edge: the lot is the segment alone, that edge is its exit
        far = int(np.argmin(on))
        p_far = pos[far] + 0.5 * elen[far]
        near = mid_edge(p_far, p_far + total - 1e-9)
    else:
        left, right = hit & (sn > 0), hit & (sn < 0)
        if not left.any() or not right.any():
            return None
        il = int(np.flatnonzero(left)[np.argmin(sn[left])])
        ir = int(np.flatnonzero(right)[np.argmax(sn[right])])
        p_l, p_r = pos[il] + t[il] * elen[il], pos[ir] + t[ir] * elen[ir]
        far, near = mid_edge(p_r, p_l), mid_edge(p_l, p_r)
    if far == near:
        return None
    lw = (far + 1 + np.arange((near - far - 1) % m)) % m
    rw = (near + 1 + np.arange((far - near - 1) % m)) % m
    if len(lw) == 0 or len(rw) == 0:
        return None
    return a[lw], b[lw], a[rw], b[rw]


def _chain_nearest(
    px: np.ndarray, py: np.ndarray, ca: np.ndarray, cb: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest point ``(qx, qy)`` on a polyline (edges ``ca → cb``) to points ``[...]``, and the signed distance.

    The distance is positive on the left of the nearest edge (inside a counter-clockwise polygon).
    """
    e = cb - ca
    el2 = np.maximum(e[:, 0] ** 2 + e[:, 1] ** 2, 1e-12)
    dx, dy = px[..., None] - ca[:, 0], py[..., None] - ca[:, 1]
    t = np.clip((dx * e[:, 0] + dy * e[:, 1]) / el2, 0.0, 1.0)
    rx, ry = dx - t * e[:, 0], dy - t * e[:, 1]
    d2 = rx * rx + ry * ry
    j = np.argmin(d2, -1)[..., None]
    qx = np.take_along_axis(ca[:, 0] + t * e[:, 0], j, -1)[..., 0]
    qy = np.take_along_axis(ca[:, 1] + t * e[:, 1], j, -1)[..., 0]
    ex, ey = e[j[..., 0], 0], e[j[..., 0], 1]
    side = ex * (py - qy) - ey * (px - qx)  # > 0: left of the edge (inside of a CCW polygon)
    dist = np.sqrt(np.take_along_axis(d2, j, -1)[..., 0])
    return qx, qy, np.where(side >= 0, dist, -dist)


def road_frame(
    px: np.ndarray, py: np.ndarray, scene: Scene
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Local road frame at points ``[...]`` from the walls (requires ``scene.walls``).

    Returns the centre ``(cx, cy)``, the unit left normal ``(nx, ny)`` (the road's heading is
    ``atan2(-nx, ny)``), the lateral offset from the centre [m] and the half width [m].
    """
    la, lb, ra, rb = scene.walls
    lx, ly, _ = _chain_nearest(px, py, la, lb)
    rx, ry, _ = _chain_nearest(px, py, ra, rb)
    wx, wy = lx - rx, ly - ry
    w = np.maximum(np.hypot(wx, wy), 1e-9)
    nx, ny = wx / w, wy / w
    cx, cy = 0.5 * (lx + rx), 0.5 * (ly + ry)
    lat = (px - cx) * nx + (py - cy) * ny
    return cx, cy, nx, ny, lat, 0.5 * w


def boundary_edges(verts: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """Edges of a polygon, oriented counter-clockwise, and whether it is convex."""
    if len(verts) < 3:
        return np.zeros((0, 2)), np.zeros((0, 2)), True
    if len(verts) > 3 and np.allclose(verts[0], verts[-1]):
        verts = verts[:-1]
    x, y = verts[:, 0], verts[:, 1]
    area2 = float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    if area2 < 0:
        verts = verts[::-1]
    a, b = verts, np.roll(verts, -1, axis=0)
    e = b - a
    cross = e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1)
    return a, b, bool(np.all(cross >= -1e-9))


@dataclass(frozen=True)
class Heading:
    """``cos h``, ``sin h`` and the signed speed of predicted states, each ``[..., T]``.

    Computed once per decision (:meth:`of`) and read by every term that needs them: with each term computing
    its own, an AIF decision took twelve cosines and sines of the same 138 × 20 headings, now two. The
    values are those each term computed itself (same operations), so decisions are unchanged bit for bit.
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


def _box_signed_distance(px: np.ndarray, py: np.ndarray, hl: np.ndarray, hw: np.ndarray) -> np.ndarray:
    """Signed distance of points (box frame) to an axis-aligned box of half extents ``hl, hw``."""
    qx = np.abs(px) - hl
    qy = np.abs(py) - hw
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
    inside = np.minimum(np.maximum(qx, qy), 0.0)
    return outside + inside


def vehicle_clearance(
    states: np.ndarray, scene: Scene, poses: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    heading: Heading | None = None,
) -> np.ndarray:
    """Separation [m] of the ego's rectangle from each other vehicle: ``[..., T, n]`` (< 0: overlap).

    ``states`` is ``[..., T, 5]``; step τ (1-based) is compared with the others at time ``τ dt``
    (:meth:`Scene.other_poses`: at constant velocity, or along their plans). The separation is the
    separating-axis gap: the largest gap between the two rectangles' projections on their four edge
    normals. It is exact for overlap (negative: the smallest push that separates them) and for
    side-by-side cars, and a lower bound of the Euclidean distance when the nearest features are two
    corners (conservative).
    """
    poses = scene.other_poses(states.shape[-2]) if poses is None else poses
    return _clearances(states, scene.others, scene.params, poses, Heading.of(states) if heading is None else heading)


def _clearances(states: np.ndarray, o: np.ndarray, p: VehicleParams, poses: tuple[np.ndarray, np.ndarray, np.ndarray],
                heading: Heading) -> np.ndarray:
    """:func:`vehicle_clearance` from the others ``o`` ``[n, 7]`` and their poses ``[T, n]`` each."""
    n = len(o)
    lead = states.shape[:-1]
    if n == 0:
        return np.full((*lead, 0), np.inf)
    ox, oy, oh = poses
    hl, hw = p.length / 2, p.width / 2
    ohl, ohw = o[:, 5] / 2, o[:, 6] / 2
    T = states.shape[-2]
    out = np.empty((*lead, n))
    _separating_gaps(_rollouts(states), rows(heading.cos, lead), rows(heading.sin, lead),
                     *(rows(q, (T, n)) for q in (ox, oy, np.cos(oh), np.sin(oh))),
                     rows(ohl, (n,))[0], rows(ohw, (n,))[0], float(hl), float(hw), out.reshape(-1, T, n))
    return out


def _rollouts(states: np.ndarray) -> np.ndarray:
    """States ``[..., T, 5]`` as a C-contiguous ``[B, T, 5]`` float64 array (a view where they already are)."""
    return rows(states, states.shape).reshape(-1, *states.shape[-2:])


def rows(a: np.ndarray | float, shape: tuple[int, ...]) -> np.ndarray:
    """``a`` broadcast to ``shape`` ``[..., T]`` as a C-contiguous float64 ``[rows, T]`` array for a compiled loop.

    A view where ``a`` already is one; otherwise one copy.
    """
    a = np.asarray(a, dtype=float)
    if a.shape != shape:
        a = np.broadcast_to(a, shape)
    return np.ascontiguousarray(a).reshape(math.prod(shape[:-1]), shape[-1])


@njit(cache=True)
def row(a, i):  # pragma: no cover
    """Row ``i`` of a compiled loop's input ``a``, or its only row: one ``[1, D]`` stands for every row."""
    return i if a.shape[0] > 1 else 0


@njit(cache=True)
def _support_gaps(st, ec, es, ax, ay, nx, ny, hl, hw, out):  # pragma: no cover
    """:func:`boundary_clearance` in a convex boundary, compiled: states ``[B, T, 5]``, edges ``[m]``, out ``[B, T]``.

    Per state the smallest over the edges of the centre's distance to the edge line minus the rectangle's
    support along its inward normal; each operation in numpy's order (bit for bit, ``tests/test_compiled.py``).
    """
    for b in range(st.shape[0]):
        for t in range(st.shape[1]):
            xb, yb, c_e, s_e = st[b, t, 0], st[b, t, 1], ec[b, t], es[b, t]
            best = np.inf
            for i in range(ax.shape[0]):
                centre = nx[i] * (xb - ax[i]) + ny[i] * (yb - ay[i])
                support = hl * abs(nx[i] * c_e + ny[i] * s_e) + hw * abs(ny[i] * c_e - nx[i] * s_e)
                best = min(best, centre - support)
            out[b, t] = best


@njit(cache=True)
def _separating_gaps(st, ec, es, ox, oy, oc, os_, ohl, ohw, hl, hw, out):  # pragma: no cover
    """:func:`vehicle_clearance`'s gaps, compiled: states ``[B, T, 5]``, others ``[T, n]``, ``out`` ``[B, T, n]``.

    Each operation in numpy's order, so the gaps are numpy's to the bit (``tests/test_compiled.py``).
    """
    for b in range(st.shape[0]):
        for t in range(st.shape[1]):
            xb, yb, c_e, s_e = st[b, t, 0], st[b, t, 1], ec[b, t], es[b, t]
            for j in range(ox.shape[1]):
                dx, dy = ox[t, j] - xb, oy[t, j] - yb  # other centre minus ego centre
                c_o, s_o = oc[t, j], os_[t, j]
                c = abs(c_e * c_o + s_e * s_o)  # |cos| and |sin| of the relative heading
                s = abs(s_e * c_o - c_e * s_o)
                g1 = abs(c_e * dx + s_e * dy) - hl - ohl[j] * c - ohw[j] * s  # on the ego's axes
                g2 = abs(c_e * dy - s_e * dx) - hw - ohl[j] * s - ohw[j] * c
                g3 = abs(c_o * dx + s_o * dy) - ohl[j] - hl * c - hw * s  # on the other's axes
                g4 = abs(c_o * dy - s_o * dx) - ohw[j] - hl * s - hw * c
                out[b, t, j] = max(max(g1, g2), max(g3, g4))


def _within_reach(
    states: np.ndarray, scene: Scene, poses: tuple[np.ndarray, np.ndarray, np.ndarray], reach: float
) -> np.ndarray:
    """Indices of the others whose separation from some rollout state may be below ``reach`` [m].

    A lower bound of the separating-axis gap of :func:`vehicle_clearance`: with ``D`` the centre distance,
    one of the ego's axes carries at least ``D/√2`` of it, and each rectangle reaches at most its half
    diagonal (the ego's: its larger half extent) along any axis. ``D`` is bounded below by the distance
    from the other's centre to the box around all rollouts' centres at that step. The others left out
    have a gap ≥ ``reach`` at every step, so they add nothing to a penalty that is zero beyond it.
    """
    ox, oy, _ = poses
    p = scene.params
    o = scene.others
    bound = np.empty(len(o))
    _reach_bounds(_rollouts(states), rows(ox, ox.shape), rows(oy, oy.shape), rows(o[:, 5], (len(o),))[0],
                  rows(o[:, 6], (len(o),))[0], max(p.length, p.width) / 2, bound)
    return np.flatnonzero(bound < reach)


@njit(cache=True)
def _reach_bounds(st, ox, oy, ol, ow, half_ext, out):  # pragma: no cover
    """:func:`_within_reach`'s lower bounds ``[n]``, compiled: states ``[B, T, 5]``, others ``[T, n]``.

    Per step the box around all rollouts' centres, the others' distances to it, their smallest over the
    steps; in the numpy version's operations (``tests/test_compiled.py``).
    """
    n = ox.shape[1]
    for j in range(n):
        out[j] = np.inf
    for t in range(st.shape[1]):
        lox = hix = st[0, t, 0]
        loy = hiy = st[0, t, 1]
        for b in range(1, st.shape[0]):
            lox, hix = min(lox, st[b, t, 0]), max(hix, st[b, t, 0])
            loy, hiy = min(loy, st[b, t, 1]), max(hiy, st[b, t, 1])
        for j in range(n):
            ddx = max(max(lox - ox[t, j], ox[t, j] - hix), 0.0)
            ddy = max(max(loy - oy[t, j], oy[t, j] - hiy), 0.0)
            out[j] = min(out[j], np.hypot(ddx, ddy))
    for j in range(n):
        out[j] = out[j] / math.sqrt(2) - half_ext - np.hypot(ol[j], ow[j]) / 2


def boundary_clearance(states: np.ndarray, scene: Scene, heading: Heading | None = None) -> np.ndarray:
    """Signed distance [m] of the ego's rectangle to the boundary: ``[..., T]`` (< 0: partly outside).

    Convex boundary: the smallest distance of the rectangle's support to each edge line (exact).
    Otherwise: the corners' distances to the nearest edge, signed by a crossing-number inside test.
    """
    lead = states.shape[:-1]
    if len(scene.edges_a) == 0:
        return np.full(lead, np.inf)
    p = scene.params
    hl, hw = p.length / 2, p.width / 2
    ex, ey = states[..., 0, None], states[..., 1, None]
    heading = Heading.of(states) if heading is None else heading
    ec, es = heading.cos[..., None], heading.sin[..., None]
    if scene.walls is not None:
        # a segment: the corners' signed distances to the side walls; the entry and exit are open
        ax, ay = _RECT_POINTS[:4, 0] * hl, _RECT_POINTS[:4, 1] * hw
        px, py = ex + ec * ax - es * ay, ey + es * ax + ec * ay  # [..., T, 4]
        la, lb, ra, rb = scene.walls
        return np.minimum(_chain_nearest(px, py, la, lb)[2], _chain_nearest(px, py, ra, rb)[2]).min(-1)
    a, b = scene.edges_a, scene.edges_b
    e = b - a
    elen = np.hypot(e[:, 0], e[:, 1])
    nx, ny = -e[:, 1] / elen, e[:, 0] / elen  # inward normal of a counter-clockwise polygon
    if scene.convex:
        out = np.empty(lead)
        m = (len(a),)
        _support_gaps(_rollouts(states), rows(heading.cos, lead), rows(heading.sin, lead),
                      *(rows(q, m)[0] for q in (a[:, 0], a[:, 1], nx, ny)), float(hl), float(hw),
                      out.reshape(-1, lead[-1]))
        return out
    ax, ay = _RECT_POINTS[:4, 0] * hl, _RECT_POINTS[:4, 1] * hw
    px = (ex + ec * ax - es * ay)[..., None]  # [..., T, 4, 1]
    py = (ey + es * ax + ec * ay)[..., None]
    t = np.clip(((px - a[:, 0]) * e[:, 0] + (py - a[:, 1]) * e[:, 1]) / elen**2, 0.0, 1.0)
    dist = np.hypot(px - a[:, 0] - t * e[:, 0], py - a[:, 1] - t * e[:, 1]).min(-1)
    y0, y1 = a[:, 1], b[:, 1]
    straddle = (y0 > py) != (y1 > py)
    xcross = a[:, 0] + (py - y0) * e[:, 0] / np.where(e[:, 1] == 0, 1e-12, e[:, 1])
    inside = (np.sum(straddle & (px < xcross), -1) % 2) == 1
    return np.where(inside, dist, -dist).min(-1)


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
        near = _within_reach(states, scene, poses, reach)
        c_raw = _clearances(states, scene.others[near], scene.params, tuple(q[:, near] for q in poses), heading)
        mob = mob[near]
    else:
        c_raw = np.full((*states.shape[:-1], 0), np.inf)
    grow = growth * np.arange(1, T + 1)[:, None] * scene.dt * mob  # [T, n]: the others' spread by then
    c_b_raw = boundary_clearance(states, scene, heading)
    p = scene.params
    gx, gy, gh = (float(g) for g in scene.goal)
    weights = np.array([
        cfg.goal, cfg.heading, cfg.heading_radius, cfg.speed, cfg.speed_radius, cfg.lot_overspeed, cfg.lot_speed,
        cfg.lateral, cfg.progress, cfg.exit_lateral, cfg.exit_lateral_radius, cfg.overspeed,
        min(p.max_speed, cfg.cruise_speed), cfg.margin, cfg.boundary_margin, cfg.safety, cfg.infeasible,
        cfg.infeasible_gap, cfg.collide, cfg.smooth, p.max_accel, p.max_steer, gx, gy, gh, np.cos(gh), np.sin(gh),
    ], dtype=float)
    n = c_raw.shape[-1]
    out = np.empty(lead)
    prev = rows(prev_action, np.shape(prev_action))  # one [1, 2] for all rollouts, or one per rollout
    _reward_rows(
        _rollouts(states), rows(actions, actions.shape).reshape(-1, T, 2),
        *(rows(q, lead) for q in (heading.speed, shrink, c_b_raw)),
        prev, np.ascontiguousarray(c_raw).reshape(math.prod(lead[:-1]), T, n),
        rows(grow, (T, n)), np.ascontiguousarray(mob, dtype=np.bool_),
        scene.spot, bool(cfg.infeasible), growth > 0, weights, out.reshape(-1, T),
    )
    return out


@njit(cache=True)
def numpy_sum(a, n):  # pragma: no cover
    """``a[:n].sum()`` in numpy's order (pairwise, 8 accumulators; ``tests/test_compiled.py``)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    if n > 128:
        m = n // 2
        m -= m % 8
        return numpy_sum(a, m) + numpy_sum(a[m:], n - m)
    r0, r1, r2, r3, r4, r5, r6, r7 = a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]
    i = 8
    while i < n - n % 8:
        r0, r1, r2, r3 = r0 + a[i], r1 + a[i + 1], r2 + a[i + 2], r3 + a[i + 3]
        r4, r5, r6, r7 = r4 + a[i + 4], r5 + a[i + 5], r6 + a[i + 6], r7 + a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[i]
        i += 1
    return res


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
def _reward_rows(st, act, v, shrink, c_b_raw, prev, c_raw, grow, mob, spot, infeasible, grows, w,
                 out):  # pragma: no cover
    """:func:`reward` of rollouts ``[B, T]`` from their clearances (``c_raw`` ``[B, T, n]``), compiled.

    The terms of the module docstring in the numpy version's operations and order, so ``R`` is its to the
    bit (``tests/test_compiled.py``); ``w`` holds the weights in the order :func:`reward` lists them.
    """
    (goal, k_head, r_head, k_speed, r_speed, k_lot, v_lot, lateral, progress, k_exit, r_exit, k_over, v_c,
     margin, b_margin, safety, k_inf, inf_gap, collide, smooth, max_a, max_s, gx, gy, gh, cg, sg) = w
    n = c_raw.shape[2]
    hinge = np.empty(n)
    for b in range(st.shape[0]):
        pb = row(prev, b)
        hit_so_far = 0.0
        for t in range(st.shape[1]):
            dx, dy = st[b, t, 0] - gx, st[b, t, 1] - gy
            dh = (st[b, t, 4] - gh + math.pi) % (2 * math.pi) - math.pi
            vb = abs(v[b, t])
            if spot:
                d = math.hypot(cg * dx + sg * dy, lateral * (cg * dy - sg * dx))
                e_h = abs(math.sin(dh))
                r = -goal * d - k_head * e_h * math.exp(-d / r_head)
                r = r - k_speed * vb * math.exp(-d / r_speed)
                over = max(0.0, vb - v_lot)
                r = r - k_lot * (over * over)
            else:  # a segment's exit: progress through it at cruise speed, toward the free place near it
                e_h = 0.5 * (1.0 - math.cos(dh))
                u, lat = cg * dx + sg * dy, cg * dy - sg * dx
                near = math.exp(-abs(u) / r_exit)
                over = max(0.0, vb - v_c)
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
                c_v = c_raw[b, t, j] - sh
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
                # P(overlap) with P = Φ(-c / growth·t) for vehicles that move (the nominal overlap for the
                # rest and for the edge). The AV's own predicted spread is open loop — it re-plans every
                # control period — and stays in the soft safety margins. At 14 m/s the margins are as wide
                # as the room to evade, and the thresholded ``worst < 0`` counted swerving and braking as the
                # same collision as driving on; the AV's own spread in P made narrow passages cost more than
                # standing (docs/controllers.md). A 0.2 s step is ~3 m: a rollout would pass through a car
                # in a step or two, so a collision is absorbing (it counts at every later step too).
                p_hit = 1.0 if cb_raw < 0 else 0.0
                for j in range(n):
                    p_hit = max(p_hit, _normal_cdf_one(-c_raw[b, t, j] / max(grow[t, j], 1e-6)))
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
) -> bool:
    """The simulator's success test (:func:`networks.geometry.parked`), with tolerances a controller may tighten."""
    s = np.asarray(state, dtype=float)
    d, e = goal_errors(s[0], s[1], s[4], tuple(goal), either_way=True)
    return d <= pos_tol and math.degrees(e) <= heading_tol_deg and abs(float(speed(s))) <= speed_tol


HOLD_TOL = (0.5, 10.0, 0.3)
"""Tighter than the success test (position [m], heading [deg], speed [m/s]): a controller holds the AV
at rest once inside these, and keeps adjusting while it is merely inside the success tolerances."""
