"""The AIF's candidate action sequences and their rollouts through the bicycle model (paper eq. 27).

One decision's candidates, in the row blocks of :class:`Blocks`: ``n_prior`` sequences sampled from the
predictor's action distribution ``p(a | S; φ)``, re-queried along each rollout every ``requery`` planning
steps (batched over the block); the previous plan; a hard stop; ``n_local`` AR(1) perturbations of the plan
(:mod:`controllers.planning`); held full-lock/straight creeping manoeuvres, one way or two-phase, so that
multi-point turns can start, and toward a spot turn-and-straighten and go-and-stop ones (a lock, then
straight on; a speed, then at rest); on a road segment, closed-loop cruise candidates (pure pursuit of a lateral
offset at a target speed). Every candidate is rolled out with the AV's parameters and the VFE monitor's
action gains through :func:`cosim.core.dynamics.compiled`'s kernel, kept as ``(x, y, v, h)``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from controllers.aif.config import AIFConfig
from controllers.planning import ar1_map, perturb
from controllers.preference import Scene, road_frame
from controllers.preference.geometry import chain_table, frame_one
from cosim.core.dynamics import VehicleParams, compiled, slip_angle, speed_one

_KERNEL = compiled()
_slip, _advance_one, _wrap = _KERNEL.slip, _KERNEL.advance, _KERNEL.wrap


@dataclass(frozen=True)
class Blocks:
    """Where each kind of candidate sits among a decision's ``B`` rows."""

    prior: slice
    """Sampled from the predictor's action distribution; row ``prior.start`` is its mean sequence."""
    plan: int
    """The previous plan, shifted by one control period."""
    stop: int
    """A hard stop, held: braking to a stand within the throttle bound."""
    local: slice
    """AR(1) perturbations of the previous plan."""
    manoeuvres: slice
    """Held creeping manoeuvres (:func:`_primitives`): throttle tracks a target speed, steering held."""
    cruise: slice
    """Road segments only: closed-loop cruise candidates (:func:`_cruise_targets`)."""
    total: int
    """``B``, the number of candidates."""

    @classmethod
    def of(cls, n_prior: int, n_local: int, n_manoeuvres: int, n_cruise: int) -> Blocks:
        """The blocks in row order: prior, plan, stop, local, manoeuvres, cruise."""
        m0 = n_prior + 2 + n_local
        c0 = m0 + n_manoeuvres
        return cls(slice(0, n_prior), n_prior, n_prior + 1, slice(n_prior + 2, m0), slice(m0, c0),
                   slice(c0, c0 + n_cruise), c0 + n_cruise)


@dataclass(frozen=True)
class Candidates:
    """One decision's candidates, rolled out."""

    blocks: Blocks
    """Where each kind sits."""
    actions: np.ndarray
    """``[B, T, 2]`` actions at the planning step."""
    states: np.ndarray
    """``[B, T, 5]`` predicted means ``[x, y, vx, vy, h]`` after each planning step."""
    heading: tuple[np.ndarray, np.ndarray]
    """``cos h``, ``sin h`` of ``states``, ``[B, T]`` each."""
    prior_mean: np.ndarray
    """``[1, 2]`` the predictor's action mean at the current state."""
    prior_std: np.ndarray
    """``[1, 2]`` its std (at least 1e-3)."""
    noise_var: np.ndarray
    """``[5]`` the state noise variance per planning step (the predictor's Σ(S_0), VFE-scaled)."""
    feedback: np.ndarray
    """``[C, T, 4]`` the cruise candidates' closed loop linearised about their rollouts, per planning step
    (:func:`cruise_feedback`): how the plant's slip angle answers a lateral and a heading error, how its
    throttle and the step's mean speed answer a speed error; ``C = 0`` off a road. The variance
    propagation steers their errors out with it (:func:`controllers.aif.efe.propagate_variance`)."""


def generate(ego: np.ndarray, goal: np.ndarray, scene: Scene, p: VehicleParams, control_dt: float,
             plan: np.ndarray, rng: np.random.Generator, pred: Any, gains: np.ndarray, noise_scale2: np.ndarray,
             cfg: AIFConfig, requery: int) -> Candidates:
    """Sample the candidates toward ``goal`` and roll them out.

    Args:
        ego: the AV's state ``[5]``.
        goal: the pose planned toward ``[3]`` (the goal, or a staging pose).
        scene: the decision's scene (its ``dt`` is the planning step).
        p: the AV's parameters.
        control_dt: the control period [s].
        plan: ``[T, 2]`` the previous plan at the planning step.
        rng: the controller's generator (local perturbations, then the prior samples).
        pred: the :class:`~controllers.aif.adapter.NumpyPredictor`.
        gains: ``[2]`` the VFE monitor's action gains (throttle, steer).
        noise_scale2: ``[5]`` the VFE monitor's state noise variance scale per planning step.
        cfg: the controller's settings.
        requery: planning steps between predictor queries (:meth:`AIFConfig.steps`).
    """
    T, rq = len(plan), requery
    dt = scene.dt
    low, high = p.action_low, p.action_high
    K, L = cfg.n_prior, cfg.n_local
    speeds = manoeuvre_speeds(cfg, float(gains[1]), p)
    switch = straighten_steps(cfg, T) if scene.spot else ()
    locks = cfg.straighten_locks if switch else ()
    prims = _primitives(p.max_steer, T, speeds, cfg.two_phase, locks, switch, bool(switch))  # [M, T, 2]
    if switch:  # and a lock held until the heading is the goal's axis, then straight on
        prims = np.concatenate([prims, aligned_turns(ego, scene, p, float(gains[1]), speeds, locks, T, dt)])
    cruise = _cruise_targets(ego, scene, p, cfg) if scene.walls is not None else np.zeros((0, 2))
    blk = Blocks.of(K, L, len(prims), len(cruise))
    B, P0, C0 = blk.total, blk.manoeuvres.start, blk.cruise.start
    acts = np.zeros((B, T, 2))
    acts[blk.manoeuvres, :, 1] = prims[:, :, 1]
    acts[blk.plan] = plan
    perturb(ar1_map(T, cfg.local_corr), rng.standard_normal((L, T, 2)), plan, np.asarray(cfg.local_std),
            low, high, acts, blk.local.start)
    # prior candidates: white noise per requery block; row 0 is the predictor's mean action sequence
    n_blocks = -(-T // rq)
    xi = rng.standard_normal((n_blocks, K, 2)) * cfg.prior_scale
    xi[:, 0] = 0.0
    states = np.empty((B, T, 5))
    # the predictor at the current state (batch 1): the first action's prior for every candidate and
    # Σ(S_0) along every rollout (docs/controllers.md)
    mean0, std0, n0 = pred.heads(ego[None], goal[None])
    std0 = np.maximum(std0, 1e-3)
    if scene.walls is not None:
        # a road segment: the lot-trained Σ(S) grows with the distance to the goal there, which is
        # extrapolation; its base level is used instead, which the VFE monitor still scales
        n0 = np.minimum(n0, pred.state_noise_std)
    noise_var = (n0**2 * noise_scale2)[0]  # [5]: the same at every state of every rollout
    goals = np.repeat(goal[None], K, 0)  # contiguous: the predictor's features take it as it is
    x, y, v, h = xyvh = np.empty((4, B))
    xyvh.T[:] = ego[0], ego[1], speed_one(ego), ego[4]
    # the rollout's constants, in the order _rollout takes them
    # the commands that give the plant what a candidate intends: the intended action over the gains
    # (AIFConfig.invert_gains; within the command bounds, so gain · bound is the most the plant gets)
    inv = 1.0 / np.asarray(gains, dtype=float) if cfg.invert_gains else np.ones(2)
    model = (*map(float, (gains[0], gains[1], p.max_accel, p.max_steer, p.wheelbase / 2, dt,
                          0.5 * (dt - control_dt), p.max_reverse_speed, p.max_speed, max(dt, 0.5), inv[0])),)
    prim_v = np.ascontiguousarray(prims[:, :, 0])
    walls = tuple(np.ascontiguousarray(w, dtype=float) for w in scene.walls) if len(cruise) else ()
    for t0 in range(0, T, rq):
        t1 = min(T, t0 + rq)
        # prior candidates: the predictor on their own states (batch K), its action held for the block
        if t0 == 0:
            mean, std = (np.repeat(q, K, axis=0) for q in (mean0, std0))
        else:
            mean, std = pred.heads(_as_states(x, y, v, h, K), goals, noise=False)[:2]
        _sample_block(mean * inv, std * inv, xi[t0 // rq], low, high, acts, t0, t1)
        # every candidate but the cruise ones knows its actions (or its closed loop) for the block
        _rollout(x, y, v, h, acts, states, 0, C0, t0, t1, blk.stop, P0, prim_v, *model)
        if len(cruise):  # the cruise candidates steer by where they are: one step at a time
            _cruise_block(x, y, v, h, acts, states, C0, cruise, *walls, float(p.wheelbase), float(inv[1]), t0, t1,
                          prim_v, *model)
    # the speed at the start of each planning step, before states[..., 2] becomes (vx, vy)
    v0 = np.concatenate([np.full((len(cruise), 1), speed_one(ego)), states[C0:, :-1, 2]], 1)
    fb = cruise_feedback(v0, acts[C0:], p, gains * inv, dt, control_dt)
    ch, sh = _velocities(states)  # the speeds in states[..., 2] become (vx, vy)
    return Candidates(blk, acts, states, (ch, sh), mean0, std0, noise_var, fb)


def cruise_feedback(v: np.ndarray, acts: np.ndarray, p: VehicleParams, loop_gain: np.ndarray, dt: float,
                    control_dt: float) -> np.ndarray:
    """The cruise candidates' closed loop (:func:`_cruise_action`) linearised per planning step: ``[C, T, 4]``.

    Pure pursuit of a point a look-ahead ``l = max(6, 0.8 |v|)`` ahead steers the slip angle by
    ``sin β = L sin α / l`` with ``α ≈ -e / l - δψ``: ``k_e = ∂β/∂e = -g_s L / l²`` [rad/m] and
    ``k_ψ = ∂β/∂ψ = -g_s L / l`` [-]; the throttle tracks the target speed over ``τ = max(dt, 0.5)``:
    ``k_v = ∂a/∂v = -g_a / τ`` [1/s]; the step moves at its middle's speed: ``m_v = 1 + k_v (dt - dt_c) / 2``
    [-]. A command at its bound does not answer (its gain is 0). ``g = loop_gain``: the plant's response to
    the intended action (the VFE monitor's gains times the commands' inversion).

    Args:
        v: ``[C, T]`` speed at the start of each planning step [m/s].
        acts: ``[C, T, 2]`` the commands of each step.
        p: the AV's parameters.
        loop_gain: ``[2]`` (throttle, steer) plant response per intended unit [-].
        dt: planning step [s].
        control_dt: control period [s].
    """
    ld = np.maximum(6.0, 0.8 * np.abs(v))
    free_s = np.abs(acts[..., 1]) < p.max_steer
    free_a = np.abs(acts[..., 0]) < p.max_accel
    out = np.empty((*v.shape, 4))
    out[..., 0] = np.where(free_s, -loop_gain[1] * p.wheelbase / ld**2, 0.0)
    out[..., 1] = np.where(free_s, -loop_gain[1] * p.wheelbase / ld, 0.0)
    out[..., 2] = np.where(free_a, -loop_gain[0] / max(dt, 0.5), 0.0)
    out[..., 3] = 1.0 + out[..., 2] * 0.5 * (dt - control_dt)
    return out


def manoeuvre_speeds(cfg: AIFConfig, steer_gain: float, p: VehicleParams) -> tuple[float, ...]:
    """The held manoeuvres' target speeds [m/s] under the VFE monitor's steering gain, ascending.

    ``cfg.primitive_speeds``; with ``invert_gains`` and a gain below 1 (a wider turning circle) also each
    times :func:`turn_radius_ratio` (at most ``max_speed``): those turn as far within the horizon as the
    nominal vehicle does, over a path longer by the ratio; the nominal speeds keep the short legs of a
    multi-point turn between two rows, which the longer paths overrun.
    """
    speeds = tuple(cfg.primitive_speeds)
    if not (cfg.invert_gains and steer_gain < 1.0):
        return speeds
    ratio = turn_radius_ratio(steer_gain, p.max_steer)
    return tuple(sorted(set(speeds) | {min(v * ratio, p.max_speed) for v in speeds}))


def turn_radius_ratio(steer_gain: float, max_steer: float) -> float:
    """The vehicle's minimum turning radius at full lock under ``steer_gain`` over the nominal one [-].

    The centre's radius is ``(L/2) / sin β`` with ``tan β = ½ tan δ`` (the kinematic bicycle); the wheel
    angle is ``min(steer_gain · max_steer, max_steer)``.
    """
    return math.sin(slip_angle(max_steer)) / math.sin(slip_angle(min(steer_gain * max_steer, max_steer)))


@njit(cache=True)
def _rollout(x, y, v, h, acts, states, r0, r1, t0, t1, stop, p0, prim_v,
             g_thr, g_steer, max_a, max_s, lr, dt, half_lag, v_rev, v_max, tau, inv_thr):  # pragma: no cover
    """Roll candidates ``r0:r1`` from planning step ``t0`` to ``t1`` through the bicycle model's kernel.

    ``x, y, v, h`` ``[B]`` are each candidate's state now (advanced in place); ``states[b, t]`` gets
    ``(x, y, v, ·, h)`` after step ``t``. Row ``stop`` brakes to a stand, rows ``p0:`` of ``prim_v`` track
    their target speed with time constant ``tau``; their throttle, the intended one times ``inv_thr``, is
    written into ``acts``. The actions are scaled by the VFE monitor's gains. A planning step of ``k``
    control periods moves at the speed of its middle, ``v + thr · half_lag`` (``half_lag = (dt − dt_c) / 2``):
    explicit Euler over the ``k`` periods travels ``k·dt_c·v + dt_c²·thr·k(k−1)/2`` on a straight line, so a
    coarse step brakes, and reaches, as far as the plant does. ``tests/test_aif_run.py`` compares the
    rollouts with :func:`cosim.core.dynamics.rollout`.
    """
    for b in range(r0, r1):
        xb, yb, vb, hb = x[b], y[b], v[b], h[b]
        steer, beta, sin_b = np.nan, 0.0, 0.0
        for t in range(t0, t1):
            if b == stop:
                acts[b, t, 0] = min(max(-vb / dt * inv_thr, -max_a), max_a)
                acts[b, t, 1] = 0.0
            elif b >= p0 and b - p0 < prim_v.shape[0]:
                acts[b, t, 0] = min(max((prim_v[b - p0, t] - vb) / tau * inv_thr, -max_a), max_a)
            if acts[b, t, 1] != steer:  # most candidates hold their steering for a block
                steer = acts[b, t, 1]
                beta = _slip(steer * g_steer, max_s)
                sin_b = math.sin(beta)
            xb, yb, vb, hb = _advance_one(xb, yb, vb, hb, acts[b, t, 0] * g_thr, beta, sin_b, max_a, lr, v_rev,
                                          v_max, dt, half_lag)
            hb = _wrap(hb)
            states[b, t, 0] = xb
            states[b, t, 1] = yb
            states[b, t, 2] = vb
            states[b, t, 4] = hb
        x[b], y[b], v[b], h[b] = xb, yb, vb, hb


@njit(cache=True)
def _as_states(x, y, v, h, n):  # pragma: no cover
    """:func:`cosim.core.dynamics.make_state` of the first ``n`` rollouts' ``(x, y, v, h)``, compiled: ``[n, 5]``."""
    out = np.empty((n, 5))
    for b in range(n):
        out[b, 0], out[b, 1], out[b, 4] = x[b], y[b], h[b]
        out[b, 2], out[b, 3] = v[b] * math.cos(h[b]), v[b] * math.sin(h[b])
    return out


@njit(cache=True)
def _sample_block(mean, std, xi, low, high, acts, t0, t1):  # pragma: no cover
    """Prior candidates' actions for planning steps ``t0:t1``: ``clip(mean + max(std, 1e-3) · ξ)``, held."""
    for b in range(mean.shape[0]):
        for j in range(2):
            a = min(max(mean[b, j] + max(std[b, j], 1e-3) * xi[b, j], low[j]), high[j])
            for t in range(t0, t1):
                acts[b, t, j] = a


@njit(cache=True)
def _velocities(states):  # pragma: no cover
    """Speeds ``states[..., 2]`` → ``(vx, vy)`` in place; returns ``cos h``, ``sin h`` ``[B, T]``."""
    B, T = states.shape[0], states.shape[1]
    ch, sh = np.empty((B, T)), np.empty((B, T))
    for b in range(B):
        for t in range(T):
            c, s = math.cos(states[b, t, 4]), math.sin(states[b, t, 4])
            v = states[b, t, 2]
            ch[b, t], sh[b, t] = c, s
            states[b, t, 2], states[b, t, 3] = v * c, v * s
    return ch, sh


def _cruise_targets(ego: np.ndarray, scene: Scene, p: VehicleParams, cfg: AIFConfig) -> np.ndarray:
    """Cruise candidates ``[C, 2]`` for a segment: (target speed [m/s], target lateral offset [m])."""
    v_c = min(p.max_speed, cfg.pref.cruise_speed)
    lat, half = road_frame(ego[0:1], ego[1:2], scene)[4:]
    room = max(0.0, float(half[0]) - p.width / 2 - cfg.pref.boundary_margin)
    offs = sorted({round(float(np.clip(lat[0] + o, -room, room)), 3) for o in cfg.cruise_offsets} | {0.0})
    return np.array([(f * v_c, o) for f in cfg.cruise_fractions for o in offs])


@njit(cache=True)
def _cruise_block(x, y, v, h, acts, states, c0, targets, la, lb, ra, rb, wheelbase, inv_steer, t0, t1, prim_v,
                  g_thr, g_steer, max_a, max_s, lr, dt, half_lag, v_rev, v_max, tau, inv_thr):  # pragma: no cover
    """The cruise candidates (rows ``c0:``) from planning step ``t0`` to ``t1``, compiled.

    One step at a time: each step's actions by where they are (:func:`_cruise_action`), commanded over
    the gains (times ``inv_thr``, ``inv_steer``, within the action bounds), then :func:`_rollout` of that step.
    """
    B = x.shape[0]
    lt, rt = chain_table(la, lb), chain_table(ra, rb)
    for t in range(t0, t1):
        for b in range(c0, B):
            thr, steer = _cruise_action(x[b], y[b], v[b], h[b], targets[b - c0, 0], targets[b - c0, 1], lt, rt,
                                        wheelbase, max_s, max_a, dt)
            acts[b, t, 0] = _clip(thr * inv_thr, -max_a, max_a)
            acts[b, t, 1] = _clip(steer * inv_steer, -max_s, max_s)
        _rollout(x, y, v, h, acts, states, c0, B, t, t + 1, -1, B, prim_v, g_thr, g_steer, max_a, max_s, lr, dt,
                 half_lag, v_rev, v_max, tau, inv_thr)


@njit(cache=True)
def _cruise_action(x, y, v, h, v_target, lat_target, lt, rt, wheelbase, max_steer, max_accel, dt):  # pragma: no cover
    """Closed-loop ``(throttle, steer)`` of one cruise candidate at ``(x, y, v, h)``, compiled.

    Pure pursuit of the point at the target lateral offset a look-ahead ``max(6, 0.8 |v|)`` ahead along the
    segment (:func:`~controllers.preference.geometry.frame_one`); the throttle tracks the target speed. The
    numpy version's operations in its order (``tests/test_compiled.py``).
    """
    cx, cy, nx, ny, _, _ = frame_one(x, y, lt, rt)
    ld = 0.8 * abs(v)
    ld = ld if ld >= 6.0 or math.isnan(ld) else 6.0
    ax, ay = cx + ny * ld, cy - nx * ld  # ahead along the road's tangent (the left normal turned right)
    cx, cy, nx, ny, _, _ = frame_one(ax, ay, lt, rt)
    tx, ty = cx + nx * lat_target, cy + ny * lat_target
    alpha = (math.atan2(ty - y, tx - x) - h + math.pi) % (2 * math.pi) - math.pi
    dist = np.hypot(tx - x, ty - y)
    dist = dist if dist >= 1e-3 or math.isnan(dist) else 1e-3
    sin_b = _clip(wheelbase * math.sin(alpha) / dist, -0.99, 0.99)  # curvature 2 sin α / d = sin β / (L/2)
    steer = _clip(math.atan(2.0 * math.tan(math.asin(sin_b))), -max_steer, max_steer)
    thr = _clip((v_target - v) / max(dt, 0.5), -max_accel, max_accel)
    return thr, steer


@njit(cache=True)
def _clip(a, low, high):  # pragma: no cover
    """``np.clip`` of one number: ``minimum(maximum(a, low), high)``, NaN kept."""
    if math.isnan(a):
        return a
    a = a if a > low else low
    return a if a < high else high


def straighten_steps(cfg: AIFConfig, T: int) -> tuple[int, ...]:
    """The planning steps at which the turn-and-straighten manoeuvres straighten (``AIFConfig.straighten_at``).

    Each fraction of the horizon's ``T`` steps, rounded, within ``1 .. T - 1`` (a turn, then a straight);
    none where the horizon has fewer than 2 steps.
    """
    if T < 2:
        return ()
    return tuple(sorted({min(T - 1, max(1, round(f * T))) for f in cfg.straighten_at}))


def aligned_turns(ego: np.ndarray, scene: Scene, p: VehicleParams, steer_gain: float, speeds: tuple[float, ...],
                  locks: tuple[float, ...], T: int, dt: float) -> np.ndarray:
    """Turn-and-straighten manoeuvres that straighten on the goal's axis: ``[N, T, 2]`` as :func:`_primitives`.

    Per speed, direction and lock either way, the heading the held lock reaches after each planning step
    (the centre turns ``v sin β / (L/2)`` [rad/s] at the plant's slip angle β, the speed tracking its
    target over ``τ = max(dt, 0.5)`` from the AV's speed as :func:`_rollout` does); where it crosses the
    goal's axis (either way round unless the goal is directed) within the horizon, straight on from the
    step that ends nearest it. The switch follows from the AV's turning circle and the goal, not from a
    fixed time. The loop is compiled (:func:`_aligned_turns`).
    """
    period = 2 * math.pi if scene.directed else math.pi
    return _aligned_turns(speed_one(ego), float(ego[4]), float(scene.goal[2]), period,
                          np.array(speeds, dtype=float), np.array(locks, dtype=float), float(steer_gain),
                          float(p.max_steer), float(p.max_accel), float(p.max_reverse_speed), float(p.max_speed),
                          float(p.wheelbase), T, float(dt))


@njit(cache=True)
def _aligned_turns(v0, h0, gh, period, speeds, locks, steer_gain, max_steer, max_accel, v_rev, v_max, wheelbase, T,
                   dt):  # pragma: no cover
    """:func:`aligned_turns`' loop, compiled: Python's float operations in its order (``tests/test_compiled.py``)."""
    tau = dt if dt > 0.5 else 0.5
    n = 0
    found = np.empty((4 * len(speeds) * len(locks), 3))  # (target speed, lock, switch step)
    for v_t in speeds:
        for s in (1.0, -1.0):
            d = s * v_t
            for lock in locks:
                for sign in (1.0, -1.0):
                    k = sign * lock
                    m = abs(k) * steer_gain
                    m = 1.0 if 1.0 < m else m
                    sin_b = math.sin(math.atan(0.5 * math.tan(m * max_steer))) * math.copysign(1.0, k)
                    v, h = v0, h0
                    e_prev = _remainder(h - gh, period)
                    for t in range(T):
                        a = (d - v) / tau
                        a = -max_accel if -max_accel > a else a
                        a = max_accel if max_accel < a else a
                        vm = v + 0.5 * a * dt
                        v = v + a * dt
                        v = -v_rev if -v_rev > v else v
                        v = v_max if v_max < v else v
                        h += vm * dt * sin_b / (wheelbase / 2)
                        e = _remainder(h - gh, period)
                        if t > 0 and e * e_prev <= 0 and abs(e - e_prev) < period / 2:
                            ts = t + 1 if abs(e) <= abs(e_prev) else t
                            if 1 <= ts <= T - 1:
                                found[n, 0], found[n, 1], found[n, 2] = d, k, ts
                                n += 1
                            break
                        e_prev = e
    out = np.zeros((n, T, 2))
    for i in range(n):
        out[i, :, 0] = found[i, 0]
        out[i, :int(found[i, 2]), 1] = found[i, 1] * max_steer
    return out


@njit(cache=True)
def _remainder(x, y):  # pragma: no cover
    """``math.remainder(x, y)`` compiled: CPython's operations (``fmod`` is exact)."""
    if math.isfinite(x) and math.isfinite(y):
        if y == 0.0:
            return np.nan
        absx, absy = abs(x), abs(y)
        m = np.fmod(absx, absy)
        c = absy - m
        if m < c:
            r = m
        elif m > c:
            r = -c
        else:
            r = m - 2.0 * np.fmod(0.5 * (absx - m), absy)
        return math.copysign(1.0, x) * r
    if math.isnan(x):
        return x
    if math.isnan(y):
        return y
    if math.isinf(x):
        return np.nan
    return x


@functools.lru_cache(maxsize=8)
def _primitives(max_steer: float, T: int, speeds: tuple[float, ...], two_phase: bool,
                locks: tuple[float, ...] = (), switch: tuple[int, ...] = (), stops: bool = False) -> np.ndarray:
    """Manoeuvres ``[M, T, 2]`` as (target speed [m/s], steer [rad]) per planning step.

    Per speed ``v``: forward or backward at ``v`` with full lock either way or straight (6), and, with
    ``two_phase``, the same for the first half of the horizon followed by the other direction with any
    of the three steerings (18 more): the start of a multi-point turn or of pulling out and re-entering a spot, which
    random samples rarely find. Then, per speed, direction, lock ``k`` of ``locks`` either way and step ``s``
    of ``switch``: ``k · max_steer`` for ``s`` steps, then straight on in the same direction (turn and
    straighten, ``2 · len(locks) · len(switch)`` per speed and direction): the end of a turn into a space,
    which a held lock overshoots and a straight one never turns; with ``stops``, straight at the speed for
    ``s`` steps, then at rest (go and stop, ``len(switch)`` more): the last creep onto a pose, which a held
    speed overshoots. Their throttle tracks the target speed inside the rollout. Each direction's rows are
    built once (:func:`_held`, :func:`_straightened`): the VFE monitor's gains add speeds that come and go.
    """
    ds = [(v, s) for v in speeds for s in (1.0, -1.0)]  # d = s · v (keyed apart: 0.0 == -0.0)
    blocks = [_held(v, s, max_steer, T, two_phase) for v, s in ds]
    blocks += [_straightened(v, s, max_steer, T, locks, switch, stops) for v, s in ds]
    blocks = [b for b in blocks if len(b)]
    return np.concatenate(blocks) if blocks else np.array([])


@functools.lru_cache(maxsize=64)
def _held(v: float, s: float, max_steer: float, T: int, two_phase: bool) -> np.ndarray:
    """:func:`_primitives`' held and two-phase rows at target speed ``d = s · v`` [m/s]: ``[3 or 12, T, 2]``."""
    d = s * v
    out = []
    for k1 in (-1.0, 0.0, 1.0):
        out.append(np.broadcast_to((d, k1 * max_steer), (T, 2)))
        if two_phase and T >= 2:
            for k2 in (-1.0, 0.0, 1.0):
                seq = np.empty((T, 2))
                seq[: T // 2] = (d, k1 * max_steer)
                seq[T // 2:] = (-d, k2 * max_steer)
                out.append(seq)
    return np.array(out)


@functools.lru_cache(maxsize=64)
def _straightened(v: float, s: float, max_steer: float, T: int, locks: tuple[float, ...], switch: tuple[int, ...],
                  stops: bool) -> np.ndarray:
    """:func:`_primitives`' turn-and-straighten and go-and-stop rows at target speed ``d = s · v`` [m/s]."""
    d = s * v
    out = []
    for k in (sign * lock for lock in locks for sign in (1.0, -1.0)):
        for ts in switch:
            seq = np.zeros((T, 2))
            seq[:, 0] = d
            seq[:ts, 1] = k * max_steer
            out.append(seq)
    for ts in switch if stops else ():
        seq = np.zeros((T, 2))
        seq[:ts, 0] = d
        out.append(seq)
    return np.array(out).reshape(-1, T, 2)
