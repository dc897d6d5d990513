"""Variational free energy monitor and bounded online refinement (paper eq. 28, Algorithm 1 lines 14–15).

The AIF controller's one-step generative model of the plant is ``N(S'; f_θ(S, a), diag σ_θ²)`` with
``f_θ`` the bicycle model (:func:`cosim.core.dynamics.step`, the AV's declared parameters) driven by the
action scaled by learned gains ``g = (g_throttle, g_steer)``, and ``σ_θ`` the learned state noise
(initially the predictor's Σ). ``θ = (log g, log σ)``. Each step the monitor compares the prediction for
the transition that just happened with the observed state::

    z²  = mean_d ((S'_obs − f_θ(S, a))_d / σ_θ,d)²            (1 for a calibrated model)
    VFE = KL[q(θ) ‖ p(θ)] − E_q[log p(S' | S, a, θ)]
        ≈ ½ ρ ‖θ − θ_0‖² / N + mean_buffer Σ_d [½ r_d² / σ_d² + log σ_d + ½ log 2π]

(a point-mass q and a Gaussian prior of precision ρ around the trained θ_0). When the mean z² over
the last ``window`` transitions passes ``threshold``, θ is fine-tuned on the bounded buffer of recent
transitions: ``iters_per_step`` steps per decision (optionally capped at ``budget_ms``), ``iterations`` in all;
each step is one Adam step on log g and the closed-form MAP update of σ given g (exact for a Gaussian
likelihood, the prior acting as ρ pseudo-observations of σ_0²). Each trigger and each finished
refinement is an event. A plant that differs from the model (process noise on, another wheelbase)
raises z²; the refinement lowers it. Optionally the predictor's own ``refine`` runs on the same buffer.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from cosim.core.dynamics import VehicleParams, step, step_one, wrap_angle


@dataclass(frozen=True)
class VFEConfig:
    """Monitor and refinement settings."""

    enabled: bool = True
    """Monitor and refine at all."""
    window: int = 20
    """Transitions over which the standardized error z² is averaged."""
    threshold: float = 4.0
    """Refine when the windowed mean z² passes this [-]; 1 is a calibrated model. The default is the
    99.9 % point of the windowed mean of a model that is 2× overconfident (:func:`threshold_from_validation`
    sets it from held-out transitions instead)."""
    buffer: int = 200
    """Bounded buffer of recent transitions used for the fine-tune."""
    iters_per_step: int = 2
    """Adam steps per decision while a refinement runs (fixed, so runs are deterministic)."""
    budget_ms: float | None = None
    """Optional cap on the fine-tune's wall time per step [ms] (one step always runs, so that a refinement
    finishes on a loaded machine too); when it bites, fewer steps run that decision
    and the decisions from then on depend on the machine's speed (``cosim redecide`` does not reproduce
    them). Off by default: same seed, same result."""
    iterations: int = 40
    """Adam steps of one refinement."""
    lr: float = 0.02
    """Adam learning rate of the log gains (Adam's steps are ≈ lr each, so the gains move at most
    ``exp(± lr · iterations)`` per refinement); the noise σ is set in closed form each step."""
    prior_precision: float = 10.0
    """ρ: precision of the Gaussian prior on θ around the trained values (the KL term of eq. 28)."""
    cooldown: int = 20
    """Steps after a refinement before the monitor may trigger again."""
    refine_predictor: bool = False
    """Also run the predictor's own ``refine`` (its action model) on the buffer, one step per decision."""


def threshold_from_validation(z2: np.ndarray, window: int, quantile: float = 0.999) -> float:
    """The windowed-mean z² a well-fitting model exceeds with probability ``1 − quantile``.

    ``z2`` are per-transition standardized errors of held-out (validation) transitions, in time order.
    """
    z2 = np.asarray(z2, dtype=float)
    if len(z2) < window:
        raise ValueError(f"need at least {window} validation transitions, got {len(z2)}")
    means = np.convolve(z2, np.ones(window) / window, mode="valid")
    return float(np.quantile(means, quantile))


class VFEMonitor:
    """Tracks the prediction error of the generative model and refines θ when it passes the threshold."""

    def __init__(self, noise_std: np.ndarray, cfg: VFEConfig | None = None, predictor: Any = None) -> None:
        self.cfg = cfg or VFEConfig()
        self.theta0 = np.concatenate([np.zeros(2), np.log(np.maximum(np.asarray(noise_std, dtype=float), 1e-4))])
        """Trained θ_0 = (log g_throttle, log g_steer, log σ [5])."""
        self.theta = self.theta0.copy()
        """Current θ."""
        self.buf: deque[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=self.cfg.buffer)
        self.z2: deque[float] = deque(maxlen=self.cfg.window)
        self.events: list[dict] = []
        """Refinement events: ``vfe_trigger`` and ``vfe_refined`` dicts."""
        self.predictor = predictor
        self._params: VehicleParams | None = None
        self._dt = 0.1
        self._opt: Any = None
        self._iters_left = 0
        self._cool = 0
        self._before = 0.0

    def warm_up(self, p: VehicleParams, dt: float) -> None:
        """Run one refinement step on made-up transitions, then :meth:`reset`.

        The first autograd pass and Adam step of a process cost ≈ 1 s (lazy imports and allocations);
        paid here, at construction, instead of at the first real trigger, where it missed deadlines.
        """
        if not self.cfg.enabled:
            return
        self._params, self._dt = p, dt
        s = np.array([5.0, 5.0, 1.0, 0.0, 0.0])
        for i in range(4):
            self.buf.append((s, np.array([0.5, 0.1]), s + 0.01 * i, np.zeros(3)))
        self._start(0)
        self._work(0)
        self.reset()

    def reset(self) -> None:
        """Forget every transition, the refinement and the events (θ back to θ_0)."""
        self.theta = self.theta0.copy()
        self.buf.clear()
        self.z2.clear()
        self.events.clear()
        self._opt, self._iters_left, self._cool = None, 0, 0

    @property
    def gains(self) -> np.ndarray:
        """Action gains ``[throttle, steer]`` of the generative model."""
        return np.exp(self.theta[:2])

    @property
    def noise_std0(self) -> np.ndarray:
        """The trained state noise std σ_0 ``[5]``."""
        return np.exp(self.theta0[2:])

    @property
    def noise_std(self) -> np.ndarray:
        """State noise std σ_θ ``[5]``."""
        return np.exp(self.theta[2:])

    @property
    def refining(self) -> bool:
        """Whether a refinement is in progress."""
        return self._iters_left > 0

    def predict(self, state: np.ndarray, action: np.ndarray, p: VehicleParams, dt: float) -> np.ndarray:
        """Mean next state under the generative model."""
        return step(np.asarray(state, dtype=float), np.asarray(action, dtype=float) * self.gains, p, dt)

    def standardized_error(self, state: np.ndarray, action: np.ndarray, nxt: np.ndarray, p: VehicleParams,
                           dt: float) -> float:
        """z² of one transition (mean over the 5 dimensions).

        :meth:`predict` of one state on floats (:func:`~cosim.core.dynamics.step_one`), in numpy's operations and
        order (the mean of five: their sum left to right, over five).
        """
        pred = step_one(state, (np.asarray(action, dtype=float) * self.gains).tolist(), p, dt)
        z2 = 0.0
        for i, (n, m, sig) in enumerate(zip(np.asarray(nxt, dtype=float).tolist(), pred, self.noise_std.tolist(),
                                            strict=True)):
            q = (wrap_angle(n - m) if i == 4 else n - m) / sig
            z2 += q * q
        return z2 / 5

    def windowed_error(self) -> float:
        """Mean z² over the last ``window`` transitions (0 before any)."""
        return float(np.fromiter(self.z2, float, len(self.z2)).mean()) if self.z2 else 0.0

    def observe(self, state: np.ndarray, action: np.ndarray, nxt: np.ndarray, goal: np.ndarray,
                p: VehicleParams, dt: float, step_index: int) -> None:
        """Record the transition ``state --action--> nxt``; trigger or continue a bounded refinement."""
        if not self.cfg.enabled:
            return
        self._params, self._dt = p, dt
        self.buf.append((np.asarray(state, float), np.asarray(action, float), np.asarray(nxt, float),
                         np.asarray(goal, float)))
        self.z2.append(self.standardized_error(state, action, nxt, p, dt))
        if self._cool > 0:
            self._cool -= 1
        if (not self.refining and self._cool == 0 and len(self.z2) == self.cfg.window
                and self.windowed_error() > self.cfg.threshold):
            self._start(step_index)
        if self.refining:
            self._work(step_index)

    # --- refinement --------------------------------------------------------------------------------

    def buffer_vfe(self, theta: np.ndarray | None = None) -> float:
        """VFE (eq. 28 as above) of the buffer under ``theta`` (default: current θ)."""
        import torch

        with torch.no_grad():
            return float(self._vfe(torch.as_tensor(self.theta if theta is None else theta), *self._tensors()))

    def _tensors(self) -> tuple[Any, Any, Any]:
        import torch

        s, a, n, _ = (np.stack(c) for c in zip(*self.buf, strict=True))
        return (torch.as_tensor(s), torch.as_tensor(a), torch.as_tensor(n))

    def _vfe(self, theta: Any, s: Any, a: Any, n: Any) -> Any:
        import torch

        assert self._params is not None
        mean = step(s, a * torch.exp(theta[:2]), self._params, self._dt)
        r = n - mean
        r = torch.cat([r[:, :4], wrap_angle(r[:, 4:5])], -1)
        log_sig = theta[2:]
        nll = (0.5 * r**2 * torch.exp(-2 * log_sig) + log_sig + 0.5 * math.log(2 * math.pi)).sum(-1).mean()
        prior = 0.5 * self.cfg.prior_precision * ((theta - torch.as_tensor(self.theta0)) ** 2).sum() / len(s)
        return nll + prior

    def _start(self, step_index: int) -> None:
        import torch

        self._theta_t = torch.tensor(self.theta[:2], requires_grad=True)
        self._opt = torch.optim.Adam([self._theta_t], lr=self.cfg.lr)
        self._iters_left = self.cfg.iterations
        self._before = self.windowed_error()
        self._vfe_before = self.buffer_vfe()
        self._t_spent = 0.0
        self.events.append({"kind": "vfe_trigger", "step": step_index, "z2": self._before,
                            "threshold": self.cfg.threshold, "buffer": len(self.buf)})

    def _noise_update(self, s: Any, a: Any, n: Any) -> None:
        """The noise part of θ in closed form: the MAP σ² of a Gaussian, shrunk toward the trained σ_0²."""
        import torch

        with torch.no_grad():
            mean = step(s, a * torch.exp(self._theta_t[:2]), self._params, self._dt)
            r = n - mean
            r = torch.cat([r[:, :4], wrap_angle(r[:, 4:5])], -1)
            rho = self.cfg.prior_precision
            var0 = np.exp(2 * self.theta0[2:])
            var = (len(s) * (r**2).mean(0).numpy() + rho * var0) / (len(s) + rho)
        self.theta[2:] = 0.5 * np.log(var)

    def _work(self, step_index: int) -> None:
        t0 = time.perf_counter()
        s, a, n = self._tensors()
        done = 0
        cap = math.inf if self.cfg.budget_ms is None else self.cfg.budget_ms
        # at least one iteration per step: on a loaded machine preparing the buffer alone can take the budget,
        # and the refinement must still progress
        while self._iters_left > 0 and done < self.cfg.iters_per_step and (
                done == 0 or (time.perf_counter() - t0) * 1e3 < cap):
            done += 1
            import torch

            loss = self._vfe(torch.cat([self._theta_t, torch.as_tensor(self.theta[2:])]), s, a, n)
            self._opt.zero_grad()
            loss.backward()
            self._opt.step()
            self._iters_left -= 1
            self.theta[:2] = self._theta_t.detach().numpy()
            self._noise_update(s, a, n)
        if self.predictor is not None and self.cfg.refine_predictor and hasattr(self.predictor, "refine"):
            st, ac, nx, go = (np.stack(c) for c in zip(*self.buf, strict=True))
            self.predictor.refine(st, ac, nx, go, steps=1)
        self._t_spent += (time.perf_counter() - t0) * 1e3
        if self._iters_left == 0:
            self._cool = self.cfg.cooldown
            after = float(np.mean([self.standardized_error(s_, a_, n_, self._params, self._dt)
                                   for s_, a_, n_, _ in list(self.buf)[-self.cfg.window:]]))
            self.z2 = deque([after] * len(self.z2), maxlen=self.cfg.window)
            self.events.append({"kind": "vfe_refined", "step": step_index, "z2_before": self._before,
                                "z2_after": after, "vfe_before": self._vfe_before, "vfe_after": self.buffer_vfe(),
                                "gains": self.gains.tolist(), "noise_std": self.noise_std.tolist(),
                                "ms": self._t_spent})
