"""What the sampling planners (AIF and MPPI) share: AR(1) perturbations of the previous plan, holding once parked.

The perturbations are a stationary AR(1) process per action component, ``w_0 = e_0``,
``w_t = ρ w_{t-1} + √(1-ρ²) e_t`` with white ``e``, scaled by a std and added to the plan: smooth
sequences explore further than white noise. Both draw them through the process's ``[T, T]`` map
(:func:`ar1_map`, :func:`perturb`, compiled).
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit

from controllers.preference import HOLD_TOL, in_spot
from cosim.core.bus import Observation
from cosim.core.dynamics import VehicleParams, braking_action


def hold(obs: Observation, ego: np.ndarray, p: VehicleParams) -> np.ndarray | None:
    """The braking action once the AV is in its spot within :data:`~controllers.preference.HOLD_TOL`, else ``None``."""
    if obs.goal_kind == "spot" and in_spot(ego, np.asarray(obs.goal, dtype=float), *HOLD_TOL,
                                             direction=obs.place.direction):
        return braking_action(ego, p, obs.dt)
    return None


@njit(cache=True)
def correlate(m, e):  # pragma: no cover
    """``einsum("ts,lsk->ltk", m, e)``: white noise ``e`` ``[L, T, k]`` through the AR(1) map ``m`` ``[T, T]``.

    Compiled, each sum from 0 over ``s`` in order, as numpy's einsum adds (``tests/test_compiled.py``).
    """
    n, T, k = e.shape
    out = np.empty((n, T, k))
    for i in range(n):
        for t in range(T):
            for j in range(k):
                acc = 0.0
                for s in range(T):
                    acc += m[t, s] * e[i, s, j]
                out[i, t, j] = acc
    return out


@njit(cache=True)
def perturb(m, e, plan, std, low, high, acts, r0):  # pragma: no cover
    """Rows ``r0:r0+L`` of ``acts``: ``clip(plan + w · std, low, high)`` with ``w`` :func:`correlate` of ``e``.

    Per element the numpy expression's operations in its order (``tests/test_compiled.py``).
    """
    w = correlate(m, e)
    for i in range(w.shape[0]):
        for t in range(w.shape[1]):
            for j in range(w.shape[2]):
                acts[r0 + i, t, j] = min(max(plan[t, j] + w[i, t, j] * std[j], low[j]), high[j])


@functools.lru_cache(maxsize=8)
def ar1_map(T: int, rho: float) -> np.ndarray:
    """``[T, T]`` lower-triangular map of white noise ``e`` to a stationary AR(1) sequence of unit variance.

    ``w_0 = e_0``, ``w_t = ρ w_{t-1} + √(1-ρ²) e_t``.
    """
    i = np.arange(T)
    m = np.where(i[:, None] >= i, rho ** np.abs(i[:, None] - i) * np.sqrt(1 - rho**2), 0.0)
    m[:, 0] = rho ** i
    m.flags.writeable = False
    return m
