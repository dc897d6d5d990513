"""Time reversal of forward drives (paper eq. 6–7), kept dynamically feasible under the bicycle model.

Reversed state (docs/predictor.md, "Reversed state"): ``S' = [x, y, -vx, -vy, h]`` — same position, same
heading, velocity negated, so the signed speed is ``v' = -v``: a car that drove forward out of its spot
reverses back in, and vice versa. (The paper's eq. 7 writes ``π - h``; with ``vx = v cos h`` that state is
not a car moving backwards along its own track, see the docs.)

Reversed action for the forward transition ``S_{t-1} --a_{t-1}--> S_t`` (reversed: ``S'_t --a'_{t-1}--> S'_{t-1}``):

- throttle: the same effective throttle, ``thr' = (v_t^clean - v_{t-1}) / dt`` where ``v_t^clean`` is the
  speed the model gives before plant noise. Without noise the reversed speed is reproduced exactly.
- steering: the wheel angle that reproduces the noise-free heading change exactly from ``S'_t``:
  ``sin β' = Δh · l_r / (v_t · dt)``, ``δ' = arctan(2 tan β')``, clipped to the bounds (and the forward
  steering where ``|v_t|`` is ~0 and steering has no effect).

Positions then match to the explicit-Euler truncation error, ``O(dt²)`` per step
(``tests/test_predictor_reverse.py`` checks both facts and the order).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cosim.core import dynamics as dyn
from cosim.core.dynamics import VehicleParams

from .forward import Dataset

_V_EPS = 1e-3
"""Speed [m/s] below which the reversed steering is taken from the forward drive (it has no effect)."""


def reverse_state(s: np.ndarray) -> np.ndarray:
    """``[x, y, vx, vy, h] -> [x, y, -vx, -vy, h]`` (an involution)."""
    out = np.array(s, dtype=float, copy=True)
    out[..., 2:4] *= -1
    return out


def reversed_actions(
    states: np.ndarray, actions: np.ndarray, p: VehicleParams, dt: float, sampler_p: VehicleParams | None = None
) -> np.ndarray:
    """Reversed action ``a'_{t-1}`` ``[T, 2]`` for each forward transition ``t-1 -> t`` of one or many drives.

    ``states`` ``[T+1, 5]`` and ``actions`` ``[T, 2]`` (or pairs ``prev [n, 5]`` via :func:`reversed_pairs`).
    ``sampler_p`` are the parameters the forward drive used (speed bounds mirrored), default ``p``.
    """
    return reversed_pairs(states[:-1], actions, states[1:], p, dt, sampler_p)


def reversed_pairs(
    prev: np.ndarray,
    action: np.ndarray,
    nxt: np.ndarray,
    p: VehicleParams,
    dt: float,
    sampler_p: VehicleParams | None = None,
) -> np.ndarray:
    """Reversed actions for forward pairs ``prev --action--> nxt`` (all ``[n, ...]``)."""
    sp = sampler_p if sampler_p is not None else p
    clean = dyn.step(prev, action, sp, dt)
    v_prev = dyn.speed(prev)
    thr = (dyn.speed(clean) - v_prev) / dt
    dh = dyn.wrap_angle(clean[..., 4] - prev[..., 4])
    v_now = dyn.speed(nxt)
    lr = p.wheelbase / 2
    safe = np.where(np.abs(v_now) < _V_EPS, 1.0, v_now)
    sin_b = np.clip(dh * lr / (safe * dt), -1.0, 1.0)
    beta = np.arcsin(sin_b)
    steer = np.arctan(2.0 * np.tan(beta))
    steer = np.where(np.abs(v_now) < _V_EPS, action[..., 1], steer)
    return dyn.clip_action(np.stack([thr, steer], -1), p)


@dataclass
class Transitions:
    """Reversed transitions ``S'_t --a'_{t-1}--> S'_{t-1}`` of many drives (the VAE's training pairs)."""

    states: np.ndarray
    """``[n, 5]`` reversed current states ``S'_t``."""
    actions: np.ndarray
    """``[n, 2]`` reversed actions ``a'_{t-1}``."""
    next_states: np.ndarray
    """``[n, 5]`` reversed next states ``S'_{t-1}`` (the paper's ``S''_{t-1}``)."""
    prev_actions: np.ndarray
    """``[n, 2]`` the reversed action applied just before (``a'_t``); zero at a drive's first reversed step."""
    goals: np.ndarray
    """``[n, 3]`` the drive's spot ``(x, y, h)``."""
    drive: np.ndarray
    """``[n]`` drive index."""
    episode: np.ndarray
    """``[n]`` episode index (for splitting by episode)."""

    def __len__(self) -> int:
        return len(self.states)

    def subset(self, mask: np.ndarray) -> Transitions:
        """The transitions where ``mask`` (bool or index array) selects."""
        return Transitions(**{k: getattr(self, k)[mask] for k in self.__dataclass_fields__})


def reverse_dataset(ds: Dataset) -> Transitions:
    """All reversed transitions of a dataset, each drive in reversed time order."""
    cfg = ds.config
    n_drives = ds.n_drives
    lengths = np.diff(ds.offsets) - 1
    drive = np.repeat(np.arange(n_drives), lengths)
    # Forward transition j of drive k: states[s0 + t - 1] -> states[s0 + t], action index s0 - k + t - 1.
    a_idx = np.arange(ds.n_transitions)
    s_prev = a_idx + drive
    prev, nxt = ds.states[s_prev], ds.states[s_prev + 1]
    ra = reversed_pairs(prev, ds.actions, nxt, cfg.params, cfg.dt, cfg.sampler_params)
    # Reversed order inside each drive: the reversed step from S'_t has "previous" action a'_t, i.e. the
    # reversed action of the forward transition t -> t+1 of the same drive.
    prev_a = np.zeros_like(ra)
    last = np.r_[ds.offsets[1:] - np.arange(1, n_drives + 1) - 1]  # index of each drive's last action
    has_next = np.ones(len(ra), dtype=bool)
    has_next[last[lengths > 0]] = False
    prev_a[has_next] = ra[np.flatnonzero(has_next) + 1]
    # Drive by drive, each in reversed time order.
    order = np.lexsort((-a_idx, drive))
    return Transitions(
        states=reverse_state(nxt)[order],
        actions=ra[order],
        next_states=reverse_state(prev)[order],
        prev_actions=prev_a[order],
        goals=ds.goals[drive][order],
        drive=drive[order],
        episode=ds.episode[drive][order],
    )
