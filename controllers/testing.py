"""Fakes for the controllers' tests: a goal-seeking predictor and a tiny in-process lot simulator (one AV or several).

:class:`GoalSeekingPredictor` has the predictor's API (``action_distribution``,
``state_noise_std``, ``params``, ``dt``) with a hand-written action distribution that points toward
the goal, so the AIF controller can be tested without a trained model. :func:`run_episode` drives one
controller in a walled lot with parked cars, using :func:`cosim.core.dynamics.step` as the plant and shapely
for the (independent) collision check; no SUMO, no bus.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from controllers.base import Controller
from controllers.preference import in_spot
from cosim.core.bus import SCHEMA_VERSION, Observation, Place, Vehicle, VehicleSpec
from cosim.core.dynamics import VehicleParams, speed, step, wrap_angle
from networks.geometry import Lot, Spot, boundary_coords, lot_place, vehicle_polygon


class GoalSeekingPredictor:
    """A predictor fake: action mean steers toward the goal and tracks a speed that ends there.

    Its std is constant, or ``wide`` times larger (to test ambiguity). It is no good at parking by
    itself (it ignores obstacles and the spot axis): the EFE has to do the rest.
    """

    def __init__(self, params: VehicleParams | None = None, dt: float = 0.1, std: tuple[float, float] = (1.0, 0.2),
                 state_noise_std: tuple[float, ...] = (0.02, 0.02, 0.05, 0.05, 0.01)) -> None:
        self.params = params or VehicleParams()
        """Vehicle parameters the model was trained with."""
        self.dt = dt
        """Step length the model was trained with [s]."""
        self.std = np.asarray(std, dtype=float)
        """Action std ``[throttle, steer]``."""
        self.state_noise_std = np.asarray(state_noise_std, dtype=float)
        """Learned state noise Σ^½ ``[5]`` (x, y [m], vx, vy [m/s], h [rad])."""
        self.calls = 0
        """Number of ``action_distribution`` calls (for cost tests)."""

    def action_distribution(self, states: np.ndarray, goals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std ``[B, 2]`` of the next action for states ``[B, 5]`` and goals ``[B, 3]``."""
        self.calls += 1
        s = np.asarray(states, dtype=float)
        g = np.asarray(goals, dtype=float)
        p = self.params
        dx, dy = g[:, 0] - s[:, 0], g[:, 1] - s[:, 1]
        d = np.hypot(dx, dy)
        alpha = wrap_angle(np.arctan2(dy, dx) - s[:, 4])
        v = speed(s)
        back = np.abs(alpha) > math.pi / 2  # goal behind: reverse toward it
        alpha_eff = np.where(back, wrap_angle(alpha + math.pi), alpha)
        v_des = np.minimum(2.0, 0.8 * d) * np.where(back, -1.0, 1.0)
        thr = np.clip(2.0 * (v_des - v), -p.max_accel, p.max_accel)
        steer = np.clip(np.where(back, -1.0, 1.0) * 1.5 * alpha_eff, -p.max_steer, p.max_steer)
        mean = np.stack([thr, steer], -1)
        return mean, np.broadcast_to(self.std, mean.shape).copy()


@dataclass
class EpisodeResult:
    """What :func:`run_episode` saw."""

    states: np.ndarray
    """``[n+1, 5]`` plant states."""
    actions: np.ndarray
    """``[n, 2]`` applied actions."""
    parked: bool
    """Ended inside the spot (the simulator's success test: 0.75 m, 15°, 0.5 m/s)."""
    collided: bool
    """Touched a parked car or left the lot."""
    steps: int
    """Steps simulated."""
    decision_ms: list[float] = field(default_factory=list)
    """Wall time of every ``act`` call [ms]."""


def make_observation(lot: Lot, ego: np.ndarray, goal: Spot | tuple[float, float, float], others: list[Vehicle],
                     k: int, dt: float, p: VehicleParams, goal_kind: str = "spot", av: str = "av0",
                     direction: str = "either") -> Observation:
    """An :class:`Observation` for an AV in ``lot`` at step ``k`` (with the spot's place when ``goal`` is a Spot)."""
    g = (goal.x, goal.y, goal.h) if isinstance(goal, Spot) else tuple(goal)
    spec = VehicleSpec(p.length, p.width, p.wheelbase, p.max_accel, p.max_steer, p.max_speed, p.max_reverse_speed)
    boundary = tuple((float(x), float(y)) for x, y in boundary_coords(lot.boundary))
    place = lot_place(lot, goal, direction) if isinstance(goal, Spot) and goal_kind == "spot" else Place()
    return Observation(SCHEMA_VERSION, "test", k, k * dt, dt, av, tuple(float(c) for c in ego), g, goal_kind,
                       boundary, tuple(others), spec, place=place)


def parked_cars(spots: list[Spot], p: VehicleParams) -> list[Vehicle]:
    """Static cars centred in ``spots``, front-in."""
    return [Vehicle(f"parked{i}", "parked", s.x, s.y, 0.0, 0.0, s.h, p.length, p.width) for i, s in enumerate(spots)]


def run_episode(ctrl: Controller, lot: Lot, start: np.ndarray, spot: Spot, parked: list[Spot], steps: int = 300,
                dt: float = 0.1, params: VehicleParams | None = None, plant: VehicleParams | None = None,
                noise_std: np.ndarray | None = None, seed: int = 0, stop_when_parked: int = 5,
                direction: str = "either") -> EpisodeResult:
    """Drive ``ctrl`` from ``start`` toward ``spot`` in ``lot`` with cars parked in ``parked``.

    ``params`` is what the observation declares, ``plant`` what the plant really is (defaults to the
    same), ``noise_std`` optional process noise ``[5]``, ``direction`` the spot goal's. Ends
    ``stop_when_parked`` steps after the AV is first in its spot, at a collision, or after ``steps``.
    """
    p = params or VehicleParams()
    plant = plant or p
    rng = np.random.default_rng(seed)
    cars = parked_cars(parked, p)
    obstacles = [vehicle_polygon(c.x, c.y, c.h, c.length, c.width) for c in cars]
    s = np.asarray(start, dtype=float)
    states, actions, ms = [s], [], []
    parked_ok, collided, in_since = False, False, None
    for k in range(steps):
        obs = make_observation(lot, s, spot, cars, k, dt, p, direction=direction)
        if k == 0:
            ctrl.reset(obs)
        t0 = time.perf_counter()
        a = ctrl.act(obs)
        ms.append((time.perf_counter() - t0) * 1e3)
        act = np.array([a.throttle, a.steer])
        noise = None if noise_std is None else rng.normal(0.0, 1.0, 5) * noise_std
        s = step(s, act, plant, dt, noise)
        s[4] = wrap_angle(s[4])
        states.append(s)
        actions.append(act)
        poly = vehicle_polygon(s[0], s[1], s[4], p.length, p.width)
        if not lot.boundary.contains(poly) or any(poly.intersects(o) for o in obstacles):
            collided = True
            break
        if in_spot(s, np.array([spot.x, spot.y, spot.h]), direction=direction):
            in_since = k if in_since is None else in_since
            if k - in_since >= stop_when_parked:
                parked_ok = True
                break
        else:
            in_since = None
    return EpisodeResult(np.array(states), np.array(actions).reshape(-1, 2), parked_ok, collided, len(actions), ms)


def run_avs(ctrls: list[Controller], lot: Lot, starts: list[np.ndarray], spots: list[Spot], parked: list[Spot],
            steps: int = 300, dt: float = 0.1, params: VehicleParams | None = None) -> tuple[list[int | None], bool]:
    """Several AVs in ``lot`` in lockstep, each driven by its controller.

    Each sees the others as ``av`` vehicles with the plans they sent (as the simulator relays them) and
    the cars in ``parked``. An AV in its spot (the success test) is held there.
    Returns the step each AV parked at (``None``: not parked) and whether any AV touched another
    vehicle or left the lot.
    """
    p = params or VehicleParams()
    cars = parked_cars(parked, p)
    obstacles = [vehicle_polygon(c.x, c.y, c.h, c.length, c.width) for c in cars]
    st = [np.asarray(s, dtype=float).copy() for s in starts]
    plans: list[tuple] = [((), 0.0, 0.0)] * len(st)
    parked_at: list[int | None] = [None] * len(st)
    for k in range(steps):
        acts = []
        for i, ctrl in enumerate(ctrls):
            others = cars + [Vehicle(f"av{j}", "av", *map(float, st[j]), p.length, p.width, *plans[j])
                             for j in range(len(st)) if j != i]
            obs = make_observation(lot, st[i], spots[i], others, k, dt, p, av=f"av{i}")
            if k == 0:
                ctrl.reset(obs)
            if parked_at[i] is not None:
                acts.append(np.zeros(2))
                continue
            a = ctrl.act(obs)
            acts.append(np.array([a.throttle, a.steer]))
            plans[i] = (a.plan, k * dt + a.plan_dt, a.plan_dt) if a.plan else ((), 0.0, 0.0)
        for i, sp in enumerate(spots):
            if parked_at[i] is None:
                st[i] = step(st[i], acts[i], p, dt)
                st[i][4] = wrap_angle(st[i][4])
                if in_spot(st[i], np.array([sp.x, sp.y, sp.h])):
                    parked_at[i] = k
                    st[i][2:4] = 0.0
        polys = [vehicle_polygon(s[0], s[1], s[4], p.length, p.width) for s in st]
        for i, poly in enumerate(polys):
            if (not lot.boundary.contains(poly) or any(poly.intersects(o) for o in obstacles)
                    or any(poly.intersects(q) for q in polys[i + 1:])):
                return parked_at, True
        if all(a is not None for a in parked_at):
            break
    return parked_at, False
