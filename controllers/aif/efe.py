"""Expected free energy of candidate action sequences (paper eq. 32–34).

For a candidate ``a_0..a_{T-1}`` the predicted states are Gaussian, ``Q(S_τ) = N(μ_τ, diag σ²_τ)``
(eq. 27): means from the bicycle model, variances from the learned state noise Σ propagated along the
trajectory. Per step (eq. 33) and summed over the horizon (eq. 34)::

    G = Σ_τ [ risk_τ + λ_amb · ambiguity_τ ] + λ_prior · Σ_q -log p(a_q | S_q; φ)
    risk_τ      = E_Q[-log C_β(S_τ)] ≈ -β R(μ_τ; clearances shrunk by κ σ_pos,τ)
    ambiguity_τ = H[Q(S_τ)] = ½ Σ_d log(2πe σ²_τ,d)

The last term is eq. 33's first term, −E_Q[log P(o, s' | s, a)] with the generative model's action
factor p(a | S; φ) (the predictor), evaluated at the states where the predictor was queried. Note
that KL[Q ‖ C_β] + H[Q] = E_Q[−log C_β]: the exact KL's −H would cancel the ambiguity; docs/controllers.md
explains why risk is the cross-entropy and ambiguity the entropy, each with its own weight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from controllers.kernels import numpy_sum, row, rows
from controllers.preference import Heading, PreferenceConfig, Scene, surprise

_LOG_2PI_E = math.log(2 * math.pi * math.e)


@dataclass(frozen=True)
class EFEConfig:
    """Weights of the EFE terms and the precision of the policy posterior."""

    ambiguity: float = 0.05
    """λ_amb: weight of the ambiguity (entropy of the predicted states) [-]."""
    prior: float = 0.05
    """λ_prior: weight of the action prior −log p(a | S; φ) from the predictor [-]."""
    gamma: float = 1.0
    """γ: precision of the policy posterior q(π) = softmax(−γ G) [-]."""
    terminal: float = 0.0
    """λ_T: the last step's risk counts ``1 + λ_T`` times (a cost-to-go beyond the horizon: a detour that
    ends better is not rejected for its middle; it lets the AV pull out and re-enter a spot) [-]."""

    def __post_init__(self) -> None:
        for name in ("ambiguity", "prior", "gamma", "terminal"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"EFEConfig.{name} must be >= 0, got {getattr(self, name)!r}")


def propagate_variance(states: np.ndarray, noise_var: np.ndarray, dt: float, wheelbase: float,
                       steer: np.ndarray, heading: Heading | None = None) -> np.ndarray:
    """Diagonal variances ``[..., T, 5]`` of the predicted states (linearised, closed form).

    Each step adds the state noise Σ; speed noise turns into heading noise (yaw rate ∝ v) and into
    position noise, heading noise turns into lateral position and velocity noise (∝ v). Cross terms
    are dropped (a diagonal Gaussian), which keeps the propagation to a few cumulative sums.

    Args:
        states: ``[..., T, 5]`` predicted means S_1..S_T.
        noise_var: state noise variances σ²_ε added per step: ``[5]`` (constant) or ``[..., T, 5]``
            (per state, e.g. the predictor's heteroscedastic Σ(S) along each rollout).
        dt: step [s].
        wheelbase: ``L`` [m] (the centre sits at ``L/2``).
        steer: ``[..., T]`` steering of each step [rad].
        heading: the states' :class:`~controllers.preference.Heading` (computed here if not given).
    """
    T = states.shape[-2]
    lead = states.shape[:-1]
    # one level [5] for every state is read as it is (one row); per-state levels as a row per state
    nv = rows(noise_var, (5,) if np.shape(noise_var) == (5,) else (*lead, 5))
    heading = Heading.of(states) if heading is None else heading
    out = np.empty((*lead, 5))
    _propagate(nv, *(rows(q, lead) for q in (steer, heading.speed, heading.cos, heading.sin)),
               float(dt), float(dt) ** 2, wheelbase / 2, out.reshape(-1, T, 5))
    return out


@njit(cache=True)
def _propagate(nv, steer, v, cos, sin, dt, dt2, half_wb, out):  # pragma: no cover
    """:func:`propagate_variance` compiled: ``out`` ``[B, T, 5]``, noise ``nv`` ``[B·T, 5]`` (per state) or ``[1, 5]``.

    In the numpy version's operations and order (its cumulative sums run left to right, as these loops),
    so the variances are its (``tests/test_compiled.py``)::

        q_v = ½ (σ²_vx + σ²_vy);  var_v = Σ q_v;  var_h = Σ σ²_h + (dt sin β / (L/2))² var_v⁻
        var_x = Σ σ²_x + dt² var_v⁻ cos² h + (v dt)² var_h⁻ sin² h   (var_y: cos ⇄ sin)
        var_vx = var_v cos² h + v² var_h sin² h + 1e-12                (var_vy: cos ⇄ sin)

    with ``⁻`` the value before the step's own noise.
    """
    T = out.shape[1]
    for b in range(out.shape[0]):
        var_v = var_h = var_x = var_y = 0.0
        last, k = np.nan, 0.0
        for t in range(T):
            i = row(nv, b * T + t)
            n_x, n_y, n_vx, n_vy, n_h = nv[i, 0], nv[i, 1], nv[i, 2], nv[i, 3], nv[i, 4]
            q_v = 0.5 * (n_vx + n_vy)
            var_v = q_v if t == 0 else var_v + q_v
            var_v_prev = var_v - q_v
            if steer[b, t] != last:  # most candidates hold their steering for a block
                last = steer[b, t]
                k = dt * math.sin(math.atan(0.5 * math.tan(last))) / half_wb
            dh = n_h + k * k * var_v_prev
            var_h = dh if t == 0 else var_h + dh
            var_h_prev = var_h - n_h
            vb = v[b, t]
            c2, s2 = cos[b, t] * cos[b, t], sin[b, t] * sin[b, t]
            vdt = vb * dt
            lat = vdt * vdt * var_h_prev
            dx = n_x + dt2 * var_v_prev * c2 + lat * s2
            dy = n_y + dt2 * var_v_prev * s2 + lat * c2
            var_x = dx if t == 0 else var_x + dx
            var_y = dy if t == 0 else var_y + dy
            v2 = vb * vb
            out[b, t, 0] = var_x
            out[b, t, 1] = var_y
            out[b, t, 2] = var_v * c2 + v2 * var_h * s2 + 1e-12
            out[b, t, 3] = var_v * s2 + v2 * var_h * c2 + 1e-12
            out[b, t, 4] = var_h


def ambiguity(var: np.ndarray) -> np.ndarray:
    """Entropy [nat] of diagonal Gaussians with variances ``[..., D]``: ``½ Σ_d log(2πe σ²_d)``."""
    out = np.empty(np.shape(var)[:-1])
    _entropy(rows(var, np.shape(var)), out.reshape(-1))
    return out


@njit(cache=True)
def _entropy(var, out):  # pragma: no cover
    """:func:`ambiguity` of each row of ``var`` ``[N, D]``, compiled, in numpy's sum order."""
    terms = np.empty(var.shape[1])
    for i in range(var.shape[0]):
        for d in range(var.shape[1]):
            terms[d] = _LOG_2PI_E + math.log(var[i, d])
        out[i] = 0.5 * numpy_sum(terms, var.shape[1])


def risk(states: np.ndarray, actions: np.ndarray, prev_action: np.ndarray, scene: Scene, pref: PreferenceConfig,
         var: np.ndarray | None = None, heading: Heading | None = None) -> np.ndarray:
    """Expected surprise under the preference, ``E_Q[−log C_β(S_τ)]`` ``[..., T]`` (eq. 29, 33)."""
    pos_std = 0.0 if var is None else np.sqrt(0.5 * (var[..., 0] + var[..., 1]))
    return surprise(states, actions, prev_action, scene, pref, pos_std, heading)


def action_nll(actions: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """−log N(a; mean, diag std²) summed over the action dimensions: ``[B]`` of actions ``[B, D]``.

    ``mean`` and ``std`` are ``[D]``, ``[1, D]`` (one distribution for all) or ``[B, D]``.
    """
    a = rows(actions, np.shape(actions))
    m, s = (rows(q, np.shape(q)) for q in (mean, std))
    out = np.empty(len(a))
    _nll(a, m, s, np.log(s), 0.5 * math.log(2 * math.pi), out)
    return out


@njit(cache=True)
def _nll(a, m, s, log_s, c, out):  # pragma: no cover
    """:func:`action_nll`, compiled: ``Σ_d ½ z_d² + log s_d + c`` with ``z = (a − m) / s``, in numpy's order."""
    terms = np.empty(a.shape[1])
    for b in range(a.shape[0]):
        mb, sb = row(m, b), row(s, b)
        for d in range(a.shape[1]):
            z = (a[b, d] - m[mb, d]) / s[sb, d]
            terms[d] = 0.5 * (z * z) + log_s[sb, d] + c
        out[b] = numpy_sum(terms, a.shape[1])


@dataclass(frozen=True)
class EFEResult:
    """G of every candidate and its terms (each summed over the horizon)."""

    G: np.ndarray
    """Expected free energy ``[B]``."""
    risk: np.ndarray
    """Σ_τ risk_τ ``[B]``."""
    ambiguity: np.ndarray
    """Σ_τ ambiguity_τ ``[B]``."""
    prior: np.ndarray
    """Σ_q −log p(a_q | S_q; φ) ``[B]``."""


def expected_free_energy(states: np.ndarray, actions: np.ndarray, prev_action: np.ndarray, scene: Scene,
                         pref: PreferenceConfig, cfg: EFEConfig, noise_var: np.ndarray,
                         prior_nll: np.ndarray | None = None, steer_gain: float = 1.0,
                         heading: Heading | None = None) -> EFEResult:
    """G (eq. 34) of ``B`` candidates.

    Args:
        states: ``[B, T, 5]`` predicted means.
        actions: ``[B, T, 2]`` the candidates' actions.
        prev_action: ``[2]`` the action applied last step.
        scene: the decision's scene.
        pref: preference weights.
        cfg: EFE weights.
        noise_var: state noise variances of the generative model per step, ``[5]`` or ``[B, T, 5]``.
        prior_nll: ``[B]`` summed −log p(a | S; φ), or ``None`` (no predictor: MPC).
        steer_gain: the generative model's steering gain (VFE-refined), for the variance propagation.
        heading: the states' :class:`~controllers.preference.Heading` (computed here if not given).
    """
    heading = Heading.of(states) if heading is None else heading
    var = propagate_variance(states, noise_var, scene.dt, scene.params.wheelbase, actions[..., 1] * steer_gain,
                             heading)
    r_t = risk(states, actions, prev_action, scene, pref, var, heading)
    r = r_t.sum(-1) + cfg.terminal * r_t[..., -1]
    amb = ambiguity(var).sum(-1)
    pri = np.zeros(len(states)) if prior_nll is None else prior_nll
    return EFEResult(r + cfg.ambiguity * amb + cfg.prior * pri, r, amb, pri)


def policy_posterior(G: np.ndarray, gamma: float) -> np.ndarray:
    """q(π) = softmax(−γ G) over candidates."""
    z = -gamma * (G - G.min())
    w = np.exp(z)
    return w / w.sum()
