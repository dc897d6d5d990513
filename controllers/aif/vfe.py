"""Variational free energy monitor and bounded online refinement (paper eq. 28, Algorithm 1 lines 14–15).

The AIF controller's one-step generative model of the plant is ``N(S'; f_θ(S, a), diag σ_θ²)`` with
``f_θ`` the bicycle model (:func:`cosim.core.dynamics.step`, the AV's declared parameters) driven by the
action scaled by learned gains ``g = (g_throttle, g_steer)``, and ``σ_θ`` the learned state noise
(initially the predictor's Σ). ``θ = (log g, log σ)``. Each step the monitor compares the prediction for
the transition that just happened with the observed state::

    z²  = mean_d ((S'_obs − f_θ(S, a))_d / σ_θ,d)²            (1 for a calibrated model)
    VFE = KL[q(θ) ‖ p(θ)] − E_q[log p(S' | S, a, θ)]
        ≈ ½ ρ ‖θ − θ_0‖² / N + mean_buffer Σ_d [½ r_d² / σ_d² + log σ_d + ½ log 2π]

(a point-mass q and a Gaussian prior of precision ρ around the trained θ_0). Two tests trigger a
refinement: the mean z² over the last ``window`` transitions passing ``threshold`` (the noise or the
model's shape is wrong), or the score statistic of the gains over the last ``score_window`` transitions
passing ``score_threshold`` (:meth:`VFEMonitor.score_statistic`: the error's projection on the gains'
sensitivity, which finds a gain mismatch too small to show in one step's z²); once refined, gains whose
posterior is still wider than ``settle_std`` are refined again as informative transitions arrive. A
refinement fine-tunes θ on the bounded buffer of recent transitions: ``iters_per_step`` steps per decision
(optionally capped at ``budget_ms``), ``iterations`` in all; each step is one Gauss–Newton step on log g
(the MAP of a model nearly linear in log g, kept within ``gain_bounds``) and the closed-form MAP update of
σ given g (exact for a Gaussian likelihood, the prior acting as ρ pseudo-observations of σ_0²). Each
trigger and each finished refinement is an event. Optionally the predictor's own ``refine`` runs on the same buffer.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from cosim.core.dynamics import VehicleParams, step, step_one, wrap_angle

_EPS = 1e-5
"""Backward-difference step in log g [-]. The kernel clips the scaled action to the actuator's bound, so at a
full-lock or full-throttle command a larger gain changes nothing and a smaller one does: the derivative from
below is the one a plant that gives less than commanded shows (within the bounds both are the same)."""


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
    iters_per_step: int = 6
    """Gauss–Newton steps per decision while a refinement runs (fixed, so runs are deterministic); the default
    is ``iterations``: a refinement finishes in the decision that triggers it (≈ 8 ms of CPU for a full
    buffer), and the next decision plans with the refined gains."""
    budget_ms: float | None = None
    """Optional cap on the fine-tune's wall time per step [ms] (one step always runs, so that a refinement
    finishes on a loaded machine too); when it bites, fewer steps run that decision
    and the decisions from then on depend on the machine's speed (``cosim redecide`` does not reproduce
    them). Off by default: same seed, same result."""
    iterations: int = 6
    """Gauss–Newton steps of one refinement (the MAP of log g converges in a few: the model is nearly
    linear in log g)."""
    score_window: int = 200
    """Transitions over which the gain score test accumulates evidence (re-evaluated at the refined θ by each
    refinement)."""
    score_threshold: float = 2 * math.log(20.0)
    """Refine when the score statistic of ``g = current`` passes this [-]. ``T / 2`` is the log posterior ratio
    of the gains one Gauss–Newton step finds over the current ones, so ``2 ln 20`` refines when the buffer
    favours the refined gains 20 : 1 (the 95 % point of T's null distribution, χ² with 2 degrees of freedom,
    for a calibrated σ). A refinement is the MAP under the prior, so one on noise moves the gains by about
    their posterior spread; a missed mismatch leaves the planner on the nominal turning circle while it
    manoeuvres out of its start pose beside parked cars."""
    settle_std: float = math.log(1.1)
    """Once refined, the gains are refined again whenever the transitions since the last refinement carry as
    much information about log g as the prior (trace of their J̃ᵀJ̃ ≥ ρ), for as long as the posterior std of
    either log gain (:attr:`VFEMonitor.gain_std`) is above this [-]: 10 %. The first refinement comes from
    about a second of manoeuvring, where the prior still shrinks the estimate toward 1, and the planner
    needs the gains during the manoeuvre, not once new evidence alone passes the 20 : 1 test. An AV at rest
    adds no information and is not refined. A value ≥ ρ^-½ (e.g. ``aif:vfe.settle_std=1``) switches it off."""
    gain_bounds: tuple[float, float] = (0.2, 3.0)
    """The range the action gains' estimates stay in [-]: positive (an actuator does not reverse the
    command) and bounded (a few poorly excited transitions cannot send the planner's model off)."""
    prior_precision: float = 10.0
    """ρ: precision of the Gaussian prior on θ around the trained values (the KL term of eq. 28)."""
    cooldown: int = 20
    """Steps after a refinement before the mean-z² test may trigger again (its window then holds new
    transitions). The score test needs none: after a refinement it is evaluated at the refined gains, at
    which the buffer's posterior score is ≈ 0."""
    noise_floor: bool = True
    """The planner's σ (:attr:`VFEMonitor.planning_noise_std`) is at least the trained σ_0: the buffer covers
    the last 20 s of one manoeuvre, so residuals that fitted gains make ≈ 0 there are no evidence of a
    smaller noise elsewhere (an over-confident planner takes tighter gaps). The monitor's own likelihood
    keeps the fitted σ (the score test and the gains' fit stay as sharp as the buffer allows); a plant
    noisier than trained still raises both."""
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
        self.score: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=self.cfg.score_window)
        """Per transition ``(J̃ᵀ r̃ [2], J̃ᵀ J̃ [2, 2])``: the whitened residual's projection on the gains'
        sensitivity at the current θ, and its information (:meth:`score_statistic`); re-evaluated over the
        buffer at the refined θ after each refinement."""
        self.events: list[dict] = []
        """Refinement events: ``vfe_trigger`` and ``vfe_refined`` dicts."""
        self.predictor = predictor
        self._params: VehicleParams | None = None
        self._dt = 0.1
        self._iters_left = 0
        self._cool = 0
        self._info = 0.0
        """Trace of the gains' information J̃ᵀJ̃ of the transitions since the last refinement (``settle_std``)."""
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
        self.score.clear()
        self.events.clear()
        self._iters_left, self._cool = 0, 0
        self._info = 0.0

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
    def planning_noise_std(self) -> np.ndarray:
        """The state noise std the planner's rollouts use ``[5]``: σ_θ, at least σ_0 with ``noise_floor``."""
        return np.maximum(self.noise_std, self.noise_std0) if self.cfg.noise_floor else self.noise_std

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

    def score_terms(self, state: np.ndarray, action: np.ndarray, nxt: np.ndarray, p: VehicleParams,
                    dt: float) -> tuple[np.ndarray, np.ndarray]:
        """One transition's ``(J̃ᵀ r̃, J̃ᵀ J̃)`` at the current gains.

        ``r̃`` is the whitened residual ``(S'_obs − f_θ(S, a)) / σ_θ`` and ``J̃ = ∂f_θ/∂log g / σ_θ`` (backward
        differences of :func:`~cosim.core.dynamics.step_one`, :data:`_EPS`): the part of the error an action
        gain explains.
        """
        g = self.gains.tolist()
        a = np.asarray(action, dtype=float).tolist()
        sig = self.noise_std
        base = np.array(step_one(state, (a[0] * g[0], a[1] * g[1]), p, dt))
        r = np.asarray(nxt, dtype=float) - base
        r[4] = wrap_angle(r[4])
        cols = []
        for j in range(2):
            gj = list(g)
            gj[j] *= math.exp(-_EPS)
            d = base - np.array(step_one(state, (a[0] * gj[0], a[1] * gj[1]), p, dt))
            d[4] = wrap_angle(d[4])
            cols.append(d / _EPS)
        jac = np.stack(cols, 1) / sig[:, None]
        rw = r / sig
        return jac.T @ rw, jac.T @ jac

    def score_statistic(self) -> float:
        """The score test of "the gains are the current ones" over the last ``score_window`` transitions.

        ``T = Sᵀ (F + ρ I)⁻¹ S`` with the posterior score ``S = Σ J̃ᵀ r̃ − ρ (log g − log g_0)`` and
        ``F = Σ J̃ᵀ J̃``: twice the log posterior gain of one Gauss–Newton step on log g, χ²₂ when the model is
        right; ≈ 0 at the MAP, so after a refinement it measures only the evidence the fit has not used.
        Unlike the mean z² it ignores the error the gains cannot explain and grows with every informative
        transition, so a gain mismatch that changes one step by less than σ still builds up to a detection.
        """
        if not self.score:
            return 0.0
        rho = self.cfg.prior_precision
        sc = np.sum([t[0] for t in self.score], axis=0) - rho * (self.theta[:2] - self.theta0[:2])
        info = np.sum([t[1] for t in self.score], axis=0) + rho * np.eye(2)
        return float(sc @ np.linalg.solve(info, sc))

    @property
    def gain_std(self) -> np.ndarray:
        """Posterior std of ``log g`` ``[2]``: ``√diag (F + ρ I)⁻¹`` over the score window (``ρ^-½`` before any)."""
        info = self.cfg.prior_precision * np.eye(2)
        if self.score:
            info = info + np.sum([t[1] for t in self.score], axis=0)
        return np.sqrt(np.diag(np.linalg.inv(info)))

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
        self.score.append(self.score_terms(state, action, nxt, p, dt))
        self._info += float(np.trace(self.score[-1][1]))
        if self._cool > 0:
            self._cool -= 1
        if not self.refining:
            if self._cool == 0 and len(self.z2) == self.cfg.window and self.windowed_error() > self.cfg.threshold:
                self._start(step_index, "z2")
            elif self.score_statistic() > self.cfg.score_threshold:
                self._start(step_index, "score")
            elif self._info >= self.cfg.prior_precision and (self.theta[:2] != self.theta0[:2]).any() \
                    and self.gain_std.max() > self.cfg.settle_std:
                self._start(step_index, "settle")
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

    def _start(self, step_index: int, test: str = "z2") -> None:
        self._iters_left = self.cfg.iterations
        self._info = 0.0
        self._before = self.windowed_error()
        self._vfe_before = self.buffer_vfe()
        self._t_spent = 0.0
        self.events.append({"kind": "vfe_trigger", "step": step_index, "z2": self._before,
                            "threshold": self.cfg.threshold, "score": self.score_statistic(),
                            "score_threshold": self.cfg.score_threshold, "test": test, "buffer": len(self.buf)})

    def _gauss_newton(self, s: np.ndarray, a: np.ndarray, n: np.ndarray) -> None:
        """One Gauss–Newton step on log g of the buffer's VFE (its MAP under the prior), kept in the bounds."""
        assert self._params is not None
        th = self.theta[:2]
        r, jac = self._whitened(s, a, n)
        rho = self.cfg.prior_precision
        info = np.einsum("ndi,ndj->ij", jac, jac) + rho * np.eye(2)
        grad = np.einsum("ndi,nd->i", jac, r) - rho * (th - self.theta0[:2])
        lo, hi = np.log(self.cfg.gain_bounds)
        self.theta[:2] = np.clip(th + np.linalg.solve(info, grad), lo, hi)

    def _whitened(self, s: np.ndarray, a: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Transitions' whitened residuals ``r̃`` ``[N, 5]`` at the current θ and ``J̃ = ∂f/∂log g / σ`` ``[N, 5, 2]``.

        The sensitivity by backward differences (:data:`_EPS`), as :meth:`score_terms` takes it per transition.
        """
        sig, th = self.noise_std, self.theta[:2]

        def resid(t: np.ndarray) -> np.ndarray:
            r = n - step(s, a * np.exp(t), self._params, self._dt)
            r[:, 4] = wrap_angle(r[:, 4])
            return r / sig

        r = resid(th)
        return r, np.stack([(resid(th - _EPS * np.eye(2)[j]) - r) / _EPS for j in range(2)], -1)

    def _noise_update(self, s: np.ndarray, a: np.ndarray, n: np.ndarray) -> None:
        """The noise part of θ in closed form: the MAP σ² of a Gaussian, shrunk toward the trained σ_0²."""
        r = n - step(s, a * self.gains, self._params, self._dt)
        r[:, 4] = wrap_angle(r[:, 4])
        rho = self.cfg.prior_precision
        var0 = np.exp(2 * self.theta0[2:])
        var = (len(s) * (r**2).mean(0) + rho * var0) / (len(s) + rho)
        self.theta[2:] = 0.5 * np.log(var)

    def _rescore(self) -> None:
        """Re-evaluate the score terms of the last ``score_window`` transitions at the current θ."""
        s, a, n, _ = (np.stack(c) for c in zip(*list(self.buf)[-self.cfg.score_window:], strict=True))
        r, jac = self._whitened(s, a, n)
        self.score.clear()
        self.score.extend(zip(np.einsum("ndi,nd->ni", jac, r), np.einsum("ndi,ndj->nij", jac, jac), strict=True))

    def _work(self, step_index: int) -> None:
        t0 = time.perf_counter()
        s, a, n, _ = (np.stack(c) for c in zip(*self.buf, strict=True))
        done = 0
        cap = math.inf if self.cfg.budget_ms is None else self.cfg.budget_ms
        # at least one iteration per step: on a loaded machine preparing the buffer alone can take the budget,
        # and the refinement must still progress
        while self._iters_left > 0 and done < self.cfg.iters_per_step and (
                done == 0 or (time.perf_counter() - t0) * 1e3 < cap):
            done += 1
            self._gauss_newton(s, a, n)
            self._iters_left -= 1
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
            self._rescore()
            self.events.append({"kind": "vfe_refined", "step": step_index, "z2_before": self._before,
                                "z2_after": after, "vfe_before": self._vfe_before, "vfe_after": self.buffer_vfe(),
                                "gains": self.gains.tolist(), "noise_std": self.noise_std.tolist(),
                                "ms": self._t_spent})
