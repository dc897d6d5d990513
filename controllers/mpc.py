"""Sampling MPC baseline (MPPI) with the true bicycle model and the AIF controller's reward.

No learned model: ``samples`` action sequences, temporally correlated Gaussian perturbations of the
previous (shifted) plan, are rolled out through :func:`cosim.core.dynamics.rollout` with the AV's own
parameters; the cost of a sequence is ``Σ_τ −log C_β(S_τ)`` (:mod:`controllers.preference`, the same preference
as the AIF controller); the plan becomes the softmax(−cost / temperature)-weighted mean of the samples
(MPPI), refined ``iterations`` times; the first action is applied (receding horizon).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controllers.base import Action, Controller, ego_of, params_of
from controllers.planning import ar1_map, hold, perturb
from controllers.preference import PreferenceConfig, Scene, surprise
from controllers.registry import register
from controllers.warmup import warm_up
from cosim.core.bus import Observation
from cosim.core.dynamics import braking_action, rollout


@dataclass(frozen=True)
class MPCConfig:
    """MPPI settings."""

    horizon_s: float = 2.0
    """Planning horizon [s]: T = round(horizon_s / dt) control periods, at least 1 (20 at 0.1 s)."""
    samples: int = 256
    """Sampled action sequences per iteration."""
    iterations: int = 2
    """MPPI refinement iterations per decision."""
    noise_std: tuple[float, float] = (2.0, 0.35)
    """Std of the perturbations (throttle [m/s²], steer [rad])."""
    noise_corr: float = 0.8
    """Correlation of successive perturbations (AR(1) coefficient) [-]; smooth samples explore further."""
    temperature: float = 2.0
    """MPPI temperature: weights ∝ exp(−(cost − min) / temperature) [-]."""
    hold_when_parked: bool = True
    """Once in the spot (:data:`~controllers.preference.HOLD_TOL`) brake and stay there instead of replanning."""
    pref: PreferenceConfig = field(default_factory=PreferenceConfig)
    """Preference C_β (shared with the AIF controller)."""


class MPPIController(Controller):
    """Model-predictive path integral control on the true bicycle model."""

    name = "mpc"

    def __init__(self, seed: int = 0, config: MPCConfig | None = None) -> None:
        self.cfg = config or MPCConfig()
        self.rng = np.random.default_rng(seed)
        self.plan: np.ndarray | None = None
        self.prev_action = np.zeros(2)

    def reset(self, obs: Observation) -> None:
        """Forget the plan."""
        self.plan = np.zeros((self.horizon(obs.dt), 2))
        self.prev_action = np.zeros(2)

    def horizon(self, dt: float) -> int:
        """The horizon in control periods of ``dt`` [s]."""
        return max(1, round(self.cfg.horizon_s / dt))

    def act(self, obs: Observation) -> Action:
        """One MPPI decision."""
        cfg = self.cfg
        ego = ego_of(obs)
        p = params_of(obs)
        if self.plan is None or len(self.plan) != self.horizon(obs.dt):
            self.reset(obs)
        if cfg.hold_when_parked and (a := hold(obs, ego, p)) is not None:
            self.prev_action = a
            return Action(float(a[0]), float(a[1]))
        scene = Scene.from_observation(obs, cfg.pref.max_others)
        low, high = p.action_low, p.action_high
        std = np.asarray(cfg.noise_std)
        plan = self.plan
        T, N = len(plan), cfg.samples
        s0 = np.broadcast_to(ego, (N, 5))
        for _ in range(cfg.iterations):
            acts = np.empty((N, T, 2))
            perturb(ar1_map(T, cfg.noise_corr), self.rng.standard_normal((N, T, 2)), plan, std, low, high, acts, 0)
            acts[0] = np.clip(plan, low, high)  # the current plan itself
            acts[1] = braking_action(ego, p, obs.dt)  # and a hard stop, held
            states = rollout(s0, acts, p, obs.dt)
            cost = surprise(states, acts, self.prev_action, scene, cfg.pref).sum(-1)
            wts = np.exp(-(cost - cost.min()) / cfg.temperature)
            wts /= wts.sum()
            plan = np.einsum("n,ntk->tk", wts, acts)
        a = np.clip(plan[0], low, high)
        self.plan = np.concatenate([plan[1:], plan[-1:]], 0)
        self.prev_action = a
        return Action(float(a[0]), float(a[1]))


def _precompile() -> None:
    warm_up(MPPIController(0))


@register("mpc", "sampling MPC (MPPI) on the true bicycle model with the AIF reward", precompile=_precompile,
          config=MPCConfig)
def _make(seed: int, config: MPCConfig | None = None) -> Controller:
    # the warm-up (compiled loops, first numpy calls) on a spare instance: the one returned has drawn
    # nothing from its generator yet, so a run's decisions depend on its seed alone
    warm_up(MPPIController(seed, config))
    return MPPIController(seed, config)
