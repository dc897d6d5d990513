"""Kinematic bicycle model: the one dynamics module of the project.

The equations are written once (the ``_k_*`` functions) and bound to Python floats (:func:`step_one`, the
simulator's AV plant), numpy and torch (:func:`step`, batched over any leading dimensions: the predictor's
forward sampler and its differentiable decoder) and numba (:func:`compiled`: :func:`rollout` for MPPI and the
AIF's candidate rollouts). docs/dynamics.md maps each equation to its function.

Frame: ENU, metres, centre of the vehicle (midpoint of the wheelbase). State vector, as in the paper
(§III-B): ``S = [x, y, vx, vy, h]`` with position ``x, y`` [m], velocity ``vx, vy`` [m/s] and heading
``h`` [rad, counter-clockwise from east]. The velocity is the signed speed ``v`` along the body axis:
``vx = v cos h``, ``vy = v sin h``; ``v < 0`` is reversing. Action ``a = [throttle, steer]``: longitudinal
acceleration [m/s²] and front wheel angle δ [rad].

Equations (explicit Euler, step ``dt``; ``l_r = L/2`` is the distance from the centre to the rear axle,
``L`` the wheelbase)::

    β     = arctan(l_r / L · tan δ)            slip angle at the centre
    x'    = x + v cos(h + β) dt
    y'    = y + v sin(h + β) dt
    h'    = h + v sin(β) / l_r · dt
    v'    = clip(v + throttle · dt, -v_rev, v_max)
    S'    = [x', y', v' cos h', v' sin h', wrap(h')] + ε,   ε ~ N(0, diag(σ²))

This is the standard model of the paper's reference [17]. The paper's eq. 9–13 writes the steering
angle δ where the heading h belongs; docs/dynamics.md gives the mapping and the reason.
"""

from __future__ import annotations

import functools
import math
import types
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

STATE_DIM = 5
"""Length of the state vector ``[x, y, vx, vy, h]``."""
ACTION_DIM = 2
"""Length of the action vector ``[throttle, steer]``."""
X, Y, VX, VY, H = range(STATE_DIM)
THROTTLE, STEER = range(ACTION_DIM)


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters and action bounds of one vehicle."""

    length: float = 4.5
    """Body length [m] (footprint for collisions and SUMO's front-bumper offset)."""
    width: float = 1.8
    """Body width [m]."""
    wheelbase: float = 2.7
    """Distance between the axles ``L`` [m]; the centre sits at ``L/2``."""
    max_accel: float = 5.0
    """Throttle bound: acceleration within ``[-max_accel, max_accel]`` [m/s²]."""
    max_steer: float = math.pi / 4
    """Steering bound: front wheel angle within ``[-max_steer, max_steer]`` [rad]."""
    max_speed: float = 15.0
    """Forward speed bound ``v_max`` [m/s]."""
    max_reverse_speed: float = 5.0
    """Reverse speed bound ``v_rev`` [m/s] (speed never below ``-v_rev``)."""

    def __post_init__(self) -> None:
        for name in ("length", "width", "wheelbase", "max_accel", "max_steer", "max_speed"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"VehicleParams.{name} must be a positive finite number, got {value!r}")
        if not (math.isfinite(self.max_reverse_speed) and self.max_reverse_speed >= 0):
            raise ValueError(f"VehicleParams.max_reverse_speed must be >= 0, got {self.max_reverse_speed!r}")
        if self.max_steer >= math.pi / 2:
            raise ValueError(f"VehicleParams.max_steer must be below pi/2 rad, got {self.max_steer!r}")

    @property
    def action_low(self) -> np.ndarray:
        """Lower action bounds ``[throttle, steer]``."""
        return np.array([-self.max_accel, -self.max_steer])

    @property
    def action_high(self) -> np.ndarray:
        """Upper action bounds ``[throttle, steer]``."""
        return np.array([self.max_accel, self.max_steer])


class _Floats:
    """The array-namespace functions the model uses, on Python floats: the one-vehicle fast path.

    Each numpy call has a fixed cost whatever the array's size, and :func:`step` makes some twenty: for the
    simulator's handful of AVs the same equations on floats (:func:`step_one`) are several times faster.
    Where numpy's float64 ufuncs call the C library, as :mod:`math` does, the results are the same.
    """

    cos = staticmethod(math.cos)
    sin = staticmethod(math.sin)
    tan = staticmethod(math.tan)
    arctan = staticmethod(math.atan)

    @staticmethod
    def clip(a: float, low: float, high: float) -> float:
        return min(max(a, low), high)


@dataclass(frozen=True)
class Kernel:
    """The bicycle model's equations on one array namespace (:func:`kernel`): the only place they are written.

    ``slip``, ``advance`` and ``euler`` are the equations of the module docstring; :func:`step`,
    :func:`step_one`, :func:`rollout` and the AIF's planner (``controllers.aif.candidates``) call them, so a
    change of the vehicle model is one edit here.
    """

    slip: Callable
    """``slip(steer, max_steer)``: β = arctan(½ tan δ) of the clipped wheel angle δ [rad]."""
    advance: Callable
    """``advance(x, y, v, h, throttle, beta, sin_beta, max_accel, lr, v_rev, v_max, dt, half_lag)``: one step of
    ``(x, y, v, h)`` with the throttle clipped; ``h'`` is returned unwrapped. Positions and heading move at
    ``v + throttle · half_lag`` when ``half_lag`` is not 0 (a planning step of several control periods)."""
    euler: Callable
    """``euler(x, y, vx, vy, h, throttle, steer, max_accel, max_steer, lr, v_rev, v_max, dt)``: one step of
    ``[x, y, vx, vy, h]`` (speed from the velocity, :attr:`slip`, :attr:`advance`, velocity from the speed, wrap)."""
    speed: Callable
    """``speed(vx, vy, h)``: ``vx cos h + vy sin h`` [m/s]."""
    wrap: Callable
    """``wrap(h)``: :func:`wrap_angle`."""


# The equations, written once on the names _cos, _sin, _tan, _arctan, _clip: kernel() binds them to a
# namespace's functions (math's below, numpy's, torch's, numba-compiled ones) and each function to the others.
_cos, _sin, _tan, _arctan, _clip = math.cos, math.sin, math.tan, math.atan, _Floats.clip


def _k_speed(vx, vy, h):
    return vx * _cos(h) + vy * _sin(h)


def _k_wrap(h):
    return (h + math.pi) % (2 * math.pi) - math.pi


def _k_slip(steer, max_steer):
    return _arctan(0.5 * _tan(_clip(steer, -max_steer, max_steer)))


def _k_advance(x, y, v, h, throttle, beta, sin_beta, max_accel, lr, v_rev, v_max, dt, half_lag):
    thr = _clip(throttle, -max_accel, max_accel)
    vm = v + thr * half_lag if half_lag != 0 else v
    x2 = x + vm * _cos(h + beta) * dt
    y2 = y + vm * _sin(h + beta) * dt
    h2 = h + vm * sin_beta / lr * dt
    v2 = _clip(v + thr * dt, -v_rev, v_max)
    return x2, y2, v2, h2


def _k_euler(x, y, vx, vy, h, throttle, steer, max_accel, max_steer, lr, v_rev, v_max, dt):
    v = _k_speed(vx, vy, h)
    beta = _k_slip(steer, max_steer)
    x2, y2, v2, h2 = _k_advance(x, y, v, h, throttle, beta, _sin(beta), max_accel, lr, v_rev, v_max, dt, 0.0)
    return x2, y2, v2 * _cos(h2), v2 * _sin(h2), _k_wrap(h2)


def kernel(cos: Callable, sin: Callable, tan: Callable, arctan: Callable, clip: Callable,
           jit: Callable | None = None) -> Kernel:
    """The model's equations bound to the given functions (numpy's, torch's, :mod:`math`'s), each through ``jit``.

    ``jit`` compiles each function (numba's ``njit``: :func:`compiled`); bound, they call each other. The
    functions are copies of one source (``_k_*``) with their own globals, so every namespace runs the same
    operations in the same order.
    """
    j = jit or (lambda f: f)
    g = dict(globals(), _cos=cos, _sin=sin, _tan=tan, _arctan=arctan, _clip=clip)
    for name in ("_k_speed", "_k_wrap", "_k_slip", "_k_advance", "_k_euler"):  # each after the ones it calls
        f = globals()[name]
        g[name] = j(types.FunctionType(f.__code__, g, name))
    return Kernel(g["_k_slip"], g["_k_advance"], g["_k_euler"], g["_k_speed"], g["_k_wrap"])


_FLOATS = kernel(math.cos, math.sin, math.tan, math.atan, _Floats.clip)
_NUMPY = kernel(np.cos, np.sin, np.tan, np.arctan, np.clip)


@functools.cache
def _torch() -> Kernel:
    import torch

    return kernel(torch.cos, torch.sin, torch.tan, torch.arctan, torch.clip)


def _kernel_of(a: Any) -> Kernel:
    """The kernel for ``a``'s namespace: torch's for tensors (torch is never imported here otherwise), numpy's."""
    return _torch() if type(a).__module__.startswith("torch") else _NUMPY


@functools.cache
def compiled() -> Kernel:
    """The kernel compiled by numba (cached, inlined into its callers), for rollout loops; numba is imported here.

    numba's cache keys a compiled caller on its own file: after editing the equations, delete the
    ``__pycache__/*.nbi`` files or a caller keeps the old ones; ``tests/test_compiled.py`` compares the
    compiled rollouts with :func:`step` and fails on a stale cache.
    """
    from numba import njit

    return kernel(math.cos, math.sin, math.tan, math.atan, njit(cache=True, inline="always")(_clip_float),
                  jit=njit(cache=True, inline="always"))


def _clip_float(a, low, high):
    return min(max(a, low), high)


def _xp(a: Any) -> Any:
    """Array namespace of ``a``: torch for tensors, numpy otherwise (torch is never imported here)."""
    if type(a).__module__.startswith("torch"):
        import torch

        return torch
    return np


def wrap_angle(h: Any) -> Any:
    """Wrap angles [rad] into ``[-pi, pi)``; numpy or torch."""
    return (h + math.pi) % (2 * math.pi) - math.pi


def speed(state: Any) -> Any:
    """Signed speed along the body axis [m/s]: ``v = vx cos h + vy sin h``."""
    return _kernel_of(state).speed(state[..., VX], state[..., VY], state[..., H])


def speed_one(state: Any) -> float:
    """:func:`speed` of one state ``[x, y, vx, vy, h]`` as a Python float (no numpy call)."""
    _, _, vx, vy, h = _floats(state)
    return _FLOATS.speed(vx, vy, h)


def _floats(v: Any) -> list[float]:
    return v.tolist() if isinstance(v, np.ndarray) else [float(c) for c in v]


def clip_action(action: Any, p: VehicleParams) -> Any:
    """Clip ``[throttle, steer]`` to the vehicle's physical bounds."""
    xp = _xp(action)
    thr = xp.clip(action[..., THROTTLE], -p.max_accel, p.max_accel)
    ste = xp.clip(action[..., STEER], -p.max_steer, p.max_steer)
    return xp.stack([thr, ste], -1)


def make_state(x: Any, y: Any, v: Any, h: Any) -> Any:
    """Build ``[x, y, vx, vy, h]`` from position [m], signed speed [m/s] and heading [rad]."""
    xp = _xp(h)
    if xp is np:
        x, y, v, h = np.broadcast_arrays(*(np.asarray(c, dtype=float) for c in (x, y, v, h)))
    return xp.stack([x, y, v * xp.cos(h), v * xp.sin(h), h], -1)


def _bounds(p: VehicleParams) -> tuple[float, float, float, float, float]:
    """``max_accel, max_steer, lr, v_rev, v_max`` of ``p``, in the order :attr:`Kernel.euler` takes them."""
    return p.max_accel, p.max_steer, p.wheelbase / 2, p.max_reverse_speed, p.max_speed


def step(state: Any, action: Any, p: VehicleParams, dt: float, noise: Any = None) -> Any:
    """Advance the bicycle model one step of ``dt`` [s].

    Args:
        state: ``[..., 5]`` states ``[x, y, vx, vy, h]``.
        action: ``[..., 2]`` actions ``[throttle, steer]``; clipped to the bounds of ``p``.
        p: vehicle parameters.
        dt: time step [s].
        noise: optional ``[..., 5]`` additive state noise ε (already scaled), e.g. ``sigma * randn``.

    Returns:
        The next states, same shape and type as ``state``.
    """
    xp = _xp(state)
    s, a = state, action
    out = xp.stack(_kernel_of(state).euler(s[..., X], s[..., Y], s[..., VX], s[..., VY], s[..., H], a[..., THROTTLE],
                                           a[..., STEER], *_bounds(p), dt), -1)
    if noise is not None:
        out = out + noise
    return out


def step_one(
    state: Any, action: Any, p: VehicleParams, dt: float, noise: Any = None
) -> tuple[float, float, float, float, float]:
    """:func:`step` of one vehicle on Python floats: the same equations without numpy's per-call cost.

    ``state`` is ``[x, y, vx, vy, h]``, ``action`` ``[throttle, steer]``, ``noise`` an optional ``[5]``
    (any sequences of numbers); returns the next state as a tuple. The simulator's plant uses it for its AVs.
    """
    x, y, vx, vy, h = _floats(state)
    throttle, steer = _floats(action)
    out = _FLOATS.euler(x, y, vx, vy, h, throttle, steer, *_bounds(p), dt)
    if noise is not None:
        out = tuple(c + e for c, e in zip(out, _floats(noise), strict=True))
    return out


def rollout(state: Any, actions: Any, p: VehicleParams, dt: float) -> Any:
    """Roll ``actions`` ``[..., T, 2]`` forward from ``state`` ``[..., 5]``; returns ``[..., T, 5]``.

    On numpy arrays a compiled loop (numba) of :attr:`Kernel.euler`: :func:`step`'s operations in its order,
    without some twenty numpy calls per step (``tests/test_compiled.py``).
    """
    xp = _xp(state)
    if xp is np:
        actions = np.asarray(actions, dtype=float)
        lead = np.broadcast_shapes(np.shape(state)[:-1], actions.shape[:-2])
        T = actions.shape[-2]
        s0 = np.ascontiguousarray(np.broadcast_to(np.asarray(state, dtype=float), (*lead, 5))).reshape(-1, 5)
        a = np.ascontiguousarray(np.broadcast_to(actions, (*lead, T, 2))).reshape(-1, T, 2)
        out = np.empty((len(s0), T, 5))
        _compiled_rollout()(s0, a, *map(float, _bounds(p)), float(dt), out)
        return out.reshape(*lead, T, 5)
    out = []
    s = state
    for t in range(actions.shape[-2]):
        s = step(s, actions[..., t, :], p, dt)
        out.append(s)
    return xp.stack(out, -2)


def _rollout_loop(s0, a, max_a, max_s, lr, v_rev, v_max, dt, out):  # pragma: no cover - compiled
    """:func:`rollout` on ``[N, 5]`` starts and ``[N, T, 2]`` actions: :attr:`Kernel.euler`, state after state."""
    for n in range(s0.shape[0]):
        x, y, vx, vy, h = s0[n, 0], s0[n, 1], s0[n, 2], s0[n, 3], s0[n, 4]
        for t in range(a.shape[1]):
            x, y, vx, vy, h = _euler_compiled(x, y, vx, vy, h, a[n, t, 0], a[n, t, 1], max_a, max_s, lr, v_rev,
                                              v_max, dt)
            out[n, t, 0], out[n, t, 1], out[n, t, 2], out[n, t, 3], out[n, t, 4] = x, y, vx, vy, h


_euler_compiled: Callable = _FLOATS.euler
"""The compiled :attr:`Kernel.euler` once :func:`_compiled_rollout` has run (numba reads it as a global)."""


@functools.cache
def _compiled_rollout() -> Any:
    """:func:`_rollout_loop` compiled by numba on first use (the simulator never rolls out: no numba import)."""
    global _euler_compiled
    from numba import njit

    _euler_compiled = compiled().euler
    return njit(cache=True)(_rollout_loop)


def slip_angle(steer: float) -> float:
    """The centre's slip angle [rad] at steering ``steer`` [rad]: ``β = atan(tan(δ) / 2)`` (mid-wheelbase)."""
    return math.atan(0.5 * math.tan(steer))


def turning_radius(steer: float, p: VehicleParams) -> float:
    """Radius [m] of the circle the centre drives at constant steering ``steer`` [rad] (``inf`` at 0)."""
    beta = slip_angle(steer)
    if beta == 0:
        return math.inf
    return (p.wheelbase / 2) / abs(math.sin(beta))


def braking_action(state: Any, p: VehicleParams, dt: float) -> np.ndarray:
    """Fallback action that brings the vehicle to a stop as fast as the throttle bound allows."""
    return np.array([_Floats.clip(-speed_one(state) / dt, -p.max_accel, p.max_accel), 0.0])


def footprint(state: Any, p: VehicleParams) -> np.ndarray:
    """Corners ``[4, 2]`` [m] of the vehicle's rectangle for one state, counter-clockwise."""
    x, y, h = float(state[X]), float(state[Y]), float(state[H])
    c, s = math.cos(h), math.sin(h)
    hl, hw = p.length / 2, p.width / 2
    local = ((hl, -hw), (hl, hw), (-hl, hw), (-hl, -hw))
    return np.array([(x + c * a - s * b, y + s * a + c * b) for a, b in local])
