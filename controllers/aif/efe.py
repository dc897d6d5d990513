"""Expected free energy of candidate action sequences (paper eq. 32–34).

For a candidate ``a_0..a_{T-1}`` the predicted states are Gaussian, ``Q(S_τ) = N(μ_τ, diag σ²_τ)``
(eq. 27): means from the bicycle model, variances from the learned state noise Σ propagated along the
trajectory (open loop for held actions; through their closed loop for the cruise candidates). Per step
(eq. 33) and summed over the horizon (eq. 34)::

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
                       steer: np.ndarray, heading: Heading | None = None,
                       feedback: tuple[slice, np.ndarray] | None = None) -> np.ndarray:
    """Diagonal variances ``[..., T, 5]`` of the predicted states (linearised, closed form).

    Each step adds the state noise Σ; speed noise turns into heading noise (yaw rate ∝ v) and into
    position noise, heading noise turns into lateral position and velocity noise (∝ v). For a candidate
    that holds its actions (open loop) cross terms are dropped (a diagonal Gaussian), which keeps the
    propagation to a few cumulative sums. The rows of ``feedback`` are closed-loop policies (the cruise
    candidates' pure pursuit and speed tracking): their errors are propagated through the linearised
    closed loop with the full covariance (:func:`_propagate_closed`), so a heading error is steered out
    instead of integrating into an ever wider lateral spread.

    Args:
        states: ``[..., T, 5]`` predicted means S_1..S_T.
        noise_var: state noise variances σ²_ε added per step: ``[5]`` (constant) or ``[..., T, 5]``
            (per state, e.g. the predictor's heteroscedastic Σ(S) along each rollout).
        dt: step [s].
        wheelbase: ``L`` [m] (the centre sits at ``L/2``).
        steer: ``[..., T]`` steering of each step [rad].
        heading: the states' :class:`~controllers.preference.Heading` (computed here if not given).
        feedback: ``(rows, gains)`` for ``states`` ``[B, T, 5]``: the closed-loop rows and their
            linearised feedback per step ``[rows, T, 4]``
            (:attr:`controllers.aif.candidates.Candidates.feedback`), or ``None`` (all open loop).
    """
    T = states.shape[-2]
    lead = states.shape[:-1]
    # one level [5] for every state is read as it is (one row); per-state levels as a row per state
    nv = rows(noise_var, (5,) if np.shape(noise_var) == (5,) else (*lead, 5))
    heading = Heading.of(states) if heading is None else heading
    out = np.empty((*lead, 5))
    args = (*(rows(q, lead) for q in (steer, heading.speed, heading.cos, heading.sin)), float(dt))
    _propagate(nv, *args, float(dt) ** 2, wheelbase / 2, out.reshape(-1, T, 5))
    if feedback is not None and feedback[0].stop > feedback[0].start:
        sl, gains = feedback
        _propagate_closed(nv, sl.start, sl.stop, np.ascontiguousarray(gains, dtype=float), *args, wheelbase / 2,
                          out.reshape(-1, T, 5))
    return out


@njit(cache=True, inline="always")
def _matmul4(X, Y, y_transposed, out):  # pragma: no cover
    """``out = X Y`` (``X Yᵀ`` with ``y_transposed``) of 4 × 4 matrices, summed left to right."""
    for r in range(4):
        for q in range(4):
            acc = 0.0
            for m in range(4):
                acc += X[r, m] * (Y[q, m] if y_transposed else Y[m, q])
            out[r, q] = acc


@njit(cache=True)
def _propagate_closed(nv, r0, r1, gains, steer, v, cos, sin, dt, half_wb, out):  # pragma: no cover
    """Variances of closed-loop rows ``r0:r1`` of ``out`` ``[B, T, 5]`` (the rest as they are), compiled.

    The error ``z = (s, e, δv, δψ)`` — along and across the mean heading, speed, heading — of a candidate
    whose actions respond to its state, linearised about its mean rollout per planning step with the
    feedback ``gains[b - r0, t] = (k_e, k_ψ, k_v, m_v)``: slip ``δβ = k_e e + k_ψ δψ``, throttle
    ``δa = k_v δv``, the step's mean speed ``δv_m = m_v δv``::

        s'  = s + dt m_v δv                 e'  = e + v dt (δψ + δβ) + dt sin β m_v δv
        δv' = (1 + dt k_v) δv               δψ' = δψ + (v dt / (L/2)) δβ + (dt sin β / (L/2)) m_v δv

    ``P' = A P Aᵀ``, turned into the next step's heading frame, plus the step's noise Σ (position noise
    turned into that frame, speed noise ½ (σ²_vx + σ²_vy), heading noise σ²_h), from ``P = 0`` at the
    current state as :func:`_propagate`. The outputs are :func:`_propagate`'s: world ``x``, ``y``
    variances from the position block, velocity variances from ``var_v`` and ``var_h``.
    """
    T = out.shape[1]
    P = np.zeros((4, 4))
    A = np.zeros((4, 4))
    AP = np.zeros((4, 4))
    for b in range(r0, r1):
        P[:, :] = 0.0
        for t in range(T):
            i = row(nv, b * T + t)
            n_x, n_y, n_vx, n_vy, n_h = nv[i, 0], nv[i, 1], nv[i, 2], nv[i, 3], nv[i, 4]
            c, s = cos[b, t], sin[b, t]
            vb = v[b, t]
            if t > 0:
                k_e, k_h, k_v, m_v = gains[b - r0, t, 0], gains[b - r0, t, 1], gains[b - r0, t, 2], gains[b - r0, t, 3]
                w = vb * dt
                kb = dt * math.sin(math.atan(0.5 * math.tan(steer[b, t]))) / half_wb
                A[:, :] = 0.0
                A[0, 0] = 1.0
                A[0, 2] = dt * m_v
                A[1, 1] = 1.0 + w * k_e
                A[1, 2] = kb * half_wb * m_v
                A[1, 3] = w * (1.0 + k_h)
                A[2, 2] = 1.0 + dt * k_v
                A[3, 1] = w / half_wb * k_e
                A[3, 2] = kb * m_v
                A[3, 3] = 1.0 + w / half_wb * k_h
                _matmul4(A, P, False, AP)
                _matmul4(AP, A, True, P)
                # into this step's frame: (s, e) turned by the heading change since the last step
                cp, sp = cos[b, t - 1], sin[b, t - 1]
                cd, sd = c * cp + s * sp, s * cp - c * sp
                for q in range(4):  # rows 0, 1 of R P
                    p0, p1 = P[0, q], P[1, q]
                    P[0, q], P[1, q] = cd * p0 + sd * p1, -sd * p0 + cd * p1
                for r in range(4):  # columns 0, 1 of (R P) Rᵀ
                    p0, p1 = P[r, 0], P[r, 1]
                    P[r, 0], P[r, 1] = cd * p0 + sd * p1, -sd * p0 + cd * p1
            c2, s2 = c * c, s * s
            P[0, 0] += n_x * c2 + n_y * s2
            P[1, 1] += n_x * s2 + n_y * c2
            P[0, 1] += (n_y - n_x) * c * s
            P[1, 0] = P[0, 1]
            P[2, 2] += 0.5 * (n_vx + n_vy)
            P[3, 3] += n_h
            cs2 = 2.0 * c * s * P[0, 1]
            out[b, t, 0] = c2 * P[0, 0] + s2 * P[1, 1] - cs2
            out[b, t, 1] = s2 * P[0, 0] + c2 * P[1, 1] + cs2
            out[b, t, 2] = P[2, 2] * c2 + vb * vb * P[3, 3] * s2 + 1e-12
            out[b, t, 3] = P[2, 2] * s2 + vb * vb * P[3, 3] * c2 + 1e-12
            out[b, t, 4] = P[3, 3]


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
                         heading: Heading | None = None,
                         feedback: tuple[slice, np.ndarray] | None = None) -> EFEResult:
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
        feedback: the closed-loop rows and their linearised feedback (:func:`propagate_variance`), or ``None``.
    """
    heading = Heading.of(states) if heading is None else heading
    var = propagate_variance(states, noise_var, scene.dt, scene.params.wheelbase, actions[..., 1] * steer_gain,
                             heading, feedback)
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
