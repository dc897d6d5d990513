"""The scene of one decision (goal, the others and their predicted poses, edges) as arrays."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from controllers.base import others_array, params_of
from controllers.kernels import interp, rows, unwrap
from controllers.preference.geometry import cached_edges, cached_walls, chain_table, frame_one
from cosim.core.bus import Observation, Vehicle
from cosim.core.dynamics import VehicleParams

TURN_OFF = math.radians(30.0)
"""The way on past an exit turns off the exit's heading when its far end's heading differs by more than
this [rad]: the shallowest angle at which a path crosses another (``aif.junction.CROSSING``); a road's
tight bend passes it too, where progress along the walls is progress along the road."""


def turns_off(goal: tuple | np.ndarray, far: tuple | np.ndarray) -> bool:
    """Whether the lot's far end ``(x, y, h)`` turns off the exit ``goal``'s heading by more than :data:`TURN_OFF`."""
    return abs(math.remainder(float(far[2]) - float(goal[2]), math.tau)) > TURN_OFF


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
    right_b)``, counter-clockwise (inside on the left of each edge). The entry and the far end are open
    (:func:`road_walls`, from ``Place.ends``): a segment is a lot whose far side is the way on."""
    directed: bool = False
    """A spot goal with a direction (``Place.direction`` not ``either``): ``goal[2]`` is the heading to end
    with (the spot's axis, reversed for ``reverse``; a staging pose's likewise) and the wrong way round costs
    more than sideways."""
    way_turns: bool = False
    """Exits only: the way on past the goal turns off the goal's heading (the lot's far end, ``Place.ends``,
    :func:`turns_off`); past the goal's line the reward then measures progress along the walls
    (:mod:`controllers.preference.objective`), not along the goal's heading."""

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
                tracks = [None if held is not None and held[j] else plan_track(obs.others[j], obs.t)
                          for j in order.tolist()]
                twice = [i for i, tr in enumerate(tracks) if tr is not None]
                plans = tuple(tracks) + (None,) * len(twice)
                others, mobile = np.concatenate([others, others[twice]]), np.concatenate([mobile, mobile[twice]])
        bnd = tuple(map(tuple, obs.boundary))
        a, b, convex = cached_edges(bnd)
        walls = cached_walls(bnd, tuple(obs.goal), tuple(obs.place.ends)) if obs.goal_kind == "exit" else None
        goal = np.asarray(obs.goal if goal is None else goal, dtype=float)
        # a staging pose faces the spot's way too: reached the wrong way round, the AV cannot turn in
        directed = obs.goal_kind == "spot" and obs.place.direction != "either"
        if directed and obs.place.direction == "reverse":
            goal = np.array([goal[0], goal[1], goal[2] + np.pi])
        dt = float(obs.dt if dt is None else dt)
        turns = walls is not None and len(obs.place.ends) == 2 and turns_off(obs.goal, obs.place.ends[1])
        return cls(goal, obs.goal_kind == "spot", p, dt, others, a, b, convex, mobile, plans, walls, directed,
                   turns)

    def other_poses(self, T: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The others' centres and headings at ``τ dt``, τ = 1..T: ``x, y, h``, each ``[T, n]``.

        At constant velocity (heading held); on a road (``walls``) at constant speed along the road, the
        angle between their way and the road's decaying by :data:`LANE_FOLLOW_TIME` (:func:`_along_road`;
        a vehicle crossing the road, more than :data:`ALONG_ROAD` off it, at constant velocity);
        or along the vehicle's plan where it sent one: from its observed pose now through the plan's
        poses, linear in between, held after the plan's end.
        """
        o = self.others
        x, y, h = (np.empty((T, len(o))) for _ in range(3))
        dt = float(self.dt)
        if self.walls is None:
            _constant_velocity(rows(o, o.shape), dt, x, y, h)
        else:
            la, lb, ra, rb = (np.ascontiguousarray(w, dtype=float) for w in self.walls)
            _along_road(rows(o, o.shape), dt, chain_table(la, lb), chain_table(ra, rb), LANE_FOLLOW_TIME, x, y, h)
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


LANE_FOLLOW_TIME = 1.0
"""A road user's heading toward or away from the road's direction decays with this time constant [s]:
a driver's preview time (lane keeping looks about a second ahead). Held for the 4 s horizon, the few
degrees of a lane-keeping sway put an oncoming car metres into the AV's half; decaying, at most
``v sin(angle) · LANE_FOLLOW_TIME`` aside (docs/controllers.md)."""


ALONG_ROAD = math.radians(45.0)
"""A road user whose way is within this of the road's direction (either way) follows the road; one more
oblique crosses it (a side approach of a junction) and keeps its velocity [rad] (:func:`_along_road`)."""


@njit(cache=True)
def _along_road(o, dt, lt, rt, tau, x, y, h):  # pragma: no cover
    """:meth:`Scene.other_poses` on a road, compiled: ``o`` ``[n, 7]`` at ``τ dt`` into ``[T, n]``.

    Each step: the road's direction at the predicted centre (the walls' :func:`frame_one`, the way
    nearer the vehicle's), the angle of its way to it times ``exp(-dt / tau)``, a step at constant speed
    along the mean of the two angles; the heading turns with the way (its slip angle kept). A vehicle
    that stands, or whose way now is more than :data:`ALONG_ROAD` off the road's, at constant velocity.
    """
    decay = math.exp(-dt / tau)
    for j in range(o.shape[0]):
        px, py = o[j, 0], o[j, 1]
        v = math.hypot(o[j, 2], o[j, 3])
        way0 = math.atan2(o[j, 3], o[j, 2]) if v > 1e-6 else o[j, 4]
        way = way0
        follows = v > 1e-6
        for t in range(x.shape[0]):
            if follows:
                _, _, nx, ny, _, _ = frame_one(px, py, lt, rt)
                road = math.atan2(-nx, ny)  # the left normal turned right
                e = (way - road + math.pi) % (2 * math.pi) - math.pi
                if abs(e) > 0.5 * math.pi:  # the other way along the road
                    road += math.pi
                    e = (way - road + math.pi) % (2 * math.pi) - math.pi
                if t == 0 and abs(e) > ALONG_ROAD:
                    follows = False
            if follows:
                e1 = e * decay
                mid = road + 0.5 * (e + e1)
                px, py = px + v * math.cos(mid) * dt, py + v * math.sin(mid) * dt
                way = road + e1
            else:
                px, py = px + o[j, 2] * dt, py + o[j, 3] * dt
            x[t, j], y[t, j] = px, py
            h[t, j] = o[j, 4] + ((way - way0 + math.pi) % (2 * math.pi) - math.pi)


@njit(cache=True)
def _along_plan(dt, ts, poses, x, y, h, j):  # pragma: no cover
    """Column ``j`` of :meth:`Scene.other_poses` along a plan ``(ts [m], poses [m, 3])``: ``np.interp`` at ``τ dt``."""
    for t in range(x.shape[0]):
        tau = (t + 1) * dt
        x[t, j] = interp(tau, ts, poses[:, 0])
        y[t, j] = interp(tau, ts, poses[:, 1])
        h[t, j] = interp(tau, ts, poses[:, 2])


FOLLOWER_HEADING = math.radians(45.0)
"""A vehicle whose path meets the AV at less than this to the AV's heading meets it from behind, at more
(beyond the diagonal) from the side [rad] (:func:`followers`)."""


def followers(ego: np.ndarray, others: np.ndarray, p: VehicleParams) -> np.ndarray:
    """``[n]`` bool: the other vehicle follows the AV — its constant-velocity path runs into the AV from behind.

    Measured in the other's frame (the direction of its velocity, its heading while it stands), the frame of
    its prediction: the AV wholly ahead of it, the AV's footprint across that direction overlapping its
    width, the AV's heading within :data:`FOLLOWER_HEADING` of it. The AV's own heading would make its
    corridor swing with every manoeuvre: a few degrees off the road puts a car in its lane 50 m behind
    metres aside, and an AV standing askew in a queue has no follower at all. On a road the follower keeps
    the gap (the rear vehicle's duty in traffic law, and the rule of responsibility-sensitive safety), so
    :class:`Scene` holds it where it is: extrapolated at constant velocity it "runs into" every candidate
    that brakes, and braking then scores no better than driving into a stopped car ahead
    (docs/controllers.md); left out altogether, nothing stops the AV reversing into it. A vehicle whose
    path passes beside the AV moves as predicted: the AV must not cut in front of it.
    """
    if not len(others):
        return np.zeros(0, dtype=bool)
    speed = np.hypot(others[:, 2], others[:, 3])
    way = np.where(speed > 1e-6, np.arctan2(others[:, 3], others[:, 2]), others[:, 4])
    c, s = np.cos(way), np.sin(way)
    dx, dy = ego[0] - others[:, 0], ego[1] - others[:, 1]
    u, w = c * dx + s * dy, c * dy - s * dx
    rel = ego[4] - way
    ca, sa = np.abs(np.cos(rel)), np.abs(np.sin(rel))
    along, across = p.length * ca + p.width * sa, p.length * sa + p.width * ca  # the AV's extent in that frame
    behind = u > (others[:, 5] + along) / 2
    same_way = np.cos(rel) > math.cos(FOLLOWER_HEADING)
    corridor = np.abs(w) < (others[:, 6] + across) / 2
    return behind & same_way & corridor


def plan_track(v: Vehicle, now: float) -> tuple[np.ndarray, np.ndarray] | None:
    """``(times [m], poses [m, 3])`` from ``v``'s pose now through the future poses of its plan, or ``None``."""
    if not v.plan:
        return None
    ts, poses = _track(np.asarray(v.plan, dtype=float).reshape(-1, 3), float(v.plan_t0 - now), float(v.plan_dt),
                       float(v.x), float(v.y), float(v.h))
    return None if len(ts) == 1 else (ts, poses)


@njit(cache=True)
def _track(plan, t_first, plan_dt, x, y, h):  # pragma: no cover
    """:func:`plan_track`'s arrays, compiled: the pose now at time 0, then the plan's poses still ahead.

    The plan's pose ``i`` is at ``t_first + plan_dt · i`` [s] from now; headings unwrapped (:func:`unwrap`).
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
    poses[:, 2] = unwrap(poses[:, 2].copy())
    return ts, poses
