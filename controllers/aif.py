"""Active-inference controller (paper §III-C, eq. 26–34, Algorithm 1 lines 13–15).

Each decision:

1. **VFE** (eq. 28): the transition that just happened is scored against the generative model; past a
   threshold the model is refined online in bounded time (:mod:`controllers.vfe`).
2. **Candidates** (eq. 27): ``n_prior`` action sequences sampled from the predictor's action
   distribution ``p(a | S; φ)``, re-queried along each rollout every ``requery`` steps (the MLP runs
   ``⌈T / requery⌉`` times per decision, batched over all candidates), plus ``n_local`` perturbations of
   the previous plan (receding horizon warm start), the plan itself, a hard stop, and six held
   full-lock/straight creeping manoeuvres (so that multi-point turns can start).
3. **Rollouts** through the bicycle model (:func:`cosim.dynamics.step`, the AV's parameters, the
   VFE-refined action gains), state noise Σ propagated as diagonal variances.
4. **EFE** (eq. 32–34, :mod:`controllers.efe`): ``G = Σ_τ risk + λ_amb ambiguity + λ_prior (−log p(a|S;φ))``.
5. **Action**: the policy posterior ``q(π) = softmax(−γ G)``; act on its argmin, a sample, or its mean
   sequence (``selection``); the first action is applied, the rest warm-starts the next decision.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from controllers.base import Action, Controller, params_of, register
from controllers.efe import EFEConfig, EFEResult, action_nll, expected_free_energy, policy_posterior
from controllers.reward import HOLD_TOL, PreferenceConfig, Scene, in_spot
from controllers.vfe import VFEConfig, VFEMonitor
from cosim.bus import Observation
from cosim.dynamics import braking_action, step


@dataclass(frozen=True)
class AIFConfig:
    """AIF controller settings (docs/controllers.md gives the reasons for the defaults)."""

    horizon: int = 20
    """Planning horizon T [steps]."""
    n_prior: int = 48
    """Candidates sampled from the predictor's action distribution."""
    n_local: int = 40
    """Candidates around the previous plan."""
    requery: int = 5
    """Query the predictor every this many steps along each candidate (its action is held in between)."""
    local_std: tuple[float, float] = (2.0, 0.35)
    """Std of the perturbations of the previous plan (throttle [m/s²], steer [rad])."""
    local_corr: float = 0.8
    """AR(1) correlation of successive perturbations [-]."""
    prior_scale: float = 1.0
    """Scale of the predictor's std when sampling candidates (1: the predictor's own) [-]."""
    selection: Literal["argmin", "sample", "average"] = "argmin"
    """argmin G, a sample of q(π), or the q(π)-weighted mean sequence."""
    hold_when_parked: bool = True
    """Once in the spot (issue 4's test) brake and stay: Algorithm 1 line 13 runs *until* parked."""
    pref: PreferenceConfig = field(default_factory=PreferenceConfig)
    """Preference C_β (eq. 29–31)."""
    efe: EFEConfig = field(default_factory=lambda: EFEConfig(gamma=0.5))
    """EFE weights and the policy precision γ."""
    vfe: VFEConfig = field(default_factory=VFEConfig)
    """Prediction-error monitor and online refinement."""

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.n_prior < 1 or self.n_local < 0 or self.requery < 1:
            raise ValueError(f"AIFConfig: horizon, n_prior, requery >= 1 and n_local >= 0 required: {self}")


class NumpyPredictor:
    """Adapts a predictor (numpy fake or torch ``MotionPredictor``) to numpy in, numpy out."""

    def __init__(self, pred: Any) -> None:
        self.pred = pred
        self._torch = hasattr(pred, "parameters")  # a torch.nn.Module takes and returns tensors

    def action_distribution(self, states: np.ndarray, goals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std ``[B, 2]``."""
        if not self._torch:
            m, s = self.pred.action_distribution(states, goals)
            return np.asarray(m, dtype=float), np.asarray(s, dtype=float)
        import torch

        m, s = self.pred.action_distribution(torch.as_tensor(states, dtype=torch.float32),
                                             torch.as_tensor(goals, dtype=torch.float32))
        return m.numpy().astype(float), s.numpy().astype(float)

    @property
    def state_noise_std(self) -> np.ndarray:
        """Σ^½ ``[5]``."""
        s = self.pred.state_noise_std
        return np.asarray(s.numpy() if hasattr(s, "numpy") else s, dtype=float)

    def refine(self, states: np.ndarray, actions: np.ndarray, nxt: np.ndarray, goals: np.ndarray,
               steps: int = 1) -> Any:
        """The predictor's own fine-tune on observed transitions (when it has one)."""
        from controllers.predictor.train import refine

        return refine(self.pred, states, actions, nxt, goals, steps=steps)


class AIFController(Controller):
    """Expected-free-energy planner over predictor-sampled candidates, with VFE refinement."""

    name = "aif"

    def __init__(self, seed: int = 0, predictor: Any = None, config: AIFConfig | None = None) -> None:
        self.cfg = config or AIFConfig()
        self.rng = np.random.default_rng(seed)
        if predictor is None:
            predictor = default_predictor()
        self.pred = predictor if isinstance(predictor, NumpyPredictor) else NumpyPredictor(predictor)
        refiner = self.pred if self.cfg.vfe.refine_predictor else None
        self.vfe = VFEMonitor(self.pred.state_noise_std, self.cfg.vfe, refiner)
        self.plan = np.zeros((self.cfg.horizon, 2))
        self.prev_action = np.zeros(2)
        self.prev_ego: np.ndarray | None = None
        self.last: EFEResult | None = None
        """The EFE terms of the last decision (for inspection and tests)."""

    @property
    def events(self) -> list[dict]:
        """VFE refinement events so far."""
        return self.vfe.events

    def reset(self, obs: Observation) -> None:
        """Forget the plan and the last transition (the refined model is kept)."""
        self.plan = np.zeros((self.cfg.horizon, 2))
        self.prev_action = np.zeros(2)
        self.prev_ego = None

    def act(self, obs: Observation) -> Action:
        """One decision: VFE update, candidate rollouts, argmin/softmax of G."""
        cfg = self.cfg
        ego = np.asarray(obs.ego, dtype=float)
        if not np.all(np.isfinite(ego)):
            raise ValueError(f"non-finite ego state {obs.ego}")
        p = params_of(obs)
        goal = np.asarray(obs.goal, dtype=float)
        if self.prev_ego is not None:
            self.vfe.observe(self.prev_ego, self.prev_action, ego, goal, p, obs.dt, obs.step)
        self.prev_ego = ego
        if cfg.hold_when_parked and obs.goal_kind == "spot" and in_spot(ego, goal, *HOLD_TOL):
            a = braking_action(ego, p, obs.dt)
            self.prev_action = a
            return Action(float(a[0]), float(a[1]))

        scene = Scene.from_observation(obs, cfg.pref.max_others)
        low, high = p.action_low, p.action_high
        T, K, L = cfg.horizon, cfg.n_prior, cfg.n_local
        prims = _primitives(p)
        B = K + L + 2 + len(prims)
        acts = np.empty((B, T, 2))
        acts[K + 2 + L:] = prims[:, None, :]
        # local candidates: the plan (row K), a hard stop (row K+1), perturbations of the plan
        w = self.rng.standard_normal((L, T, 2))
        for t in range(1, T):
            w[:, t] = cfg.local_corr * w[:, t - 1] + np.sqrt(1 - cfg.local_corr**2) * w[:, t]
        acts[K] = self.plan
        acts[K + 1] = braking_action(ego, p, obs.dt)
        acts[K + 2:K + 2 + L] = np.clip(self.plan + w * np.asarray(cfg.local_std), low, high)
        # prior candidates: sampled from p(a | S; φ) block by block, during the rollout
        n_blocks = -(-T // cfg.requery)
        xi = self.rng.standard_normal((n_blocks, K, 2)) * cfg.prior_scale
        xi[:, 0] = 0.0  # the predictor's mean action sequence
        gains = self.vfe.gains
        goals = np.broadcast_to(goal, (B, 3))
        s = np.broadcast_to(ego, (B, 5)).copy()
        states = np.empty((B, T, 5))
        prior_nll = np.zeros(B)
        for t in range(T):
            if t % cfg.requery == 0:
                mean, std = self.pred.action_distribution(s, goals)
                std = np.maximum(std, 1e-3)
                acts[:K, t:t + cfg.requery] = np.clip(mean[:K] + std[:K] * xi[t // cfg.requery], low, high)[:, None]
                prior_nll += action_nll(acts[:, t], mean, std)
            s = step(s, acts[:, t] * gains, p, obs.dt)
            states[:, t] = s
        res = expected_free_energy(states, acts, self.prev_action, scene, cfg.pref, cfg.efe,
                                   self.vfe.noise_std**2, prior_nll, float(gains[1]))
        self.last = res
        if cfg.selection == "argmin":
            seq = acts[int(np.argmin(res.G))]
        else:
            q = policy_posterior(res.G, cfg.efe.gamma)
            seq = acts[int(self.rng.choice(B, p=q))] if cfg.selection == "sample" else np.einsum("b,btk->tk", q, acts)
        a = np.clip(seq[0], low, high)
        self.plan = np.concatenate([seq[1:], seq[-1:]], 0)
        self.prev_action = a
        return Action(float(a[0]), float(a[1]))


def _primitives(p: Any) -> np.ndarray:
    """Held manoeuvres ``[6, 2]``: creep forward/backward at full lock either way or straight.

    Cheap candidates that let the planner start a multi-point turn its samples rarely find.
    """
    thr = 0.3 * p.max_accel
    return np.array([(s * thr, k * p.max_steer) for s in (1.0, -1.0) for k in (-1.0, 0.0, 1.0)])


def default_predictor() -> Any:
    """The shipped predictor (issue 3); the goal-seeking fake, with a warning, until it is available."""
    try:
        from controllers.predictor import load_predictor  # type: ignore[attr-defined]
    except ImportError:
        from controllers.testing import GoalSeekingPredictor

        print("cosim controller aif: controllers.predictor.load_predictor not available; using the "
              "goal-seeking fake predictor", file=sys.stderr)
        return GoalSeekingPredictor()
    return load_predictor(None)


@register("aif", "active inference: predictor-sampled candidates, min expected free energy, VFE refinement")
def _make(seed: int) -> Controller:
    try:
        import torch

        torch.set_num_threads(1)  # one controller process per AV on a 2-core machine
    except ImportError:
        pass
    return AIFController(seed)
