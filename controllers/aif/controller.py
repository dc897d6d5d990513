"""Active-inference controller (paper §III-C, eq. 26–34, Algorithm 1 lines 13–15).

Each decision:

1. **VFE** (eq. 28): the transition that just happened is scored against the generative model; past a
   threshold the model is refined online in bounded time (:mod:`controllers.aif.vfe`).
2. **Target** (:mod:`controllers.aif.behaviour`): the goal, or a staging pose; the preference, with or
   without the growing margin.
3. **Candidates** (eq. 27, :mod:`controllers.aif.candidates`): sampled from the predictor's action
   distribution ``p(a | S; φ)`` along their rollouts, the previous plan and its perturbations, a hard stop,
   creeping manoeuvres and, on roads, cruise candidates; rolled out through the bicycle model with the
   VFE-refined action gains.
4. **EFE** (eq. 32–34, :mod:`controllers.aif.efe`): ``G = Σ_τ risk + λ_amb ambiguity + λ_prior (−log p(a|S;φ))``.
5. **Action**: the policy posterior ``q(π) = softmax(−γ G)``; act on its argmin, a sample, or its mean
   sequence (``selection``); the first action is applied, the rest warm-starts the next decision.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from controllers.aif.adapter import NumpyPredictor, default_predictor
from controllers.aif.behaviour import SpotBehaviour
from controllers.aif.candidates import Candidates, generate
from controllers.aif.config import AIFConfig
from controllers.aif.efe import EFEResult, action_nll, expected_free_energy, policy_posterior
from controllers.aif.junction import Slowing, brake_for, creep_for, must_yield, tracks_of
from controllers.aif.vfe import VFEMonitor
from controllers.base import Action, Controller, ego_of, params_of
from controllers.planning import hold
from controllers.preference import Heading, Scene
from cosim.core.bus import MAX_PLAN, Observation
from cosim.core.dynamics import braking_action
from cosim.core.errors import UserError


class PeriodMismatch(UserError):
    """The predictor's training period differs from the run's step length: its one-step model is another.

    A user error: the controller process stops with one line, the run records ``controller_lost``.
    """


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
        self.behaviour = SpotBehaviour(self.cfg)
        """Approach, re-entry and unstick states."""
        self._steps = self.cfg.steps(0.1)
        """The horizon in counts at the last observation's period (:meth:`AIFConfig.steps`)."""
        self.plan = np.zeros((self._steps.horizon * self._steps.plan_step, 2))
        """The chosen sequence at the control period (each planning step's action repeated)."""
        self.prev_action = np.zeros(2)
        self.prev_ego: np.ndarray | None = None
        self.last: EFEResult | None = None
        """The EFE terms of the last decision (for inspection and tests)."""
        self.last_rollout: tuple[np.ndarray, np.ndarray] | None = None
        """Candidates ``[B, T, 2]`` and their predicted means ``[B, T, 5]`` of the last decision."""
        self._sent = 0
        self._waiting = False
        """Giving way to a crossing vehicle at the last decision (:mod:`controllers.aif.junction`)."""
        self._creeping = False
        """Giving way since the gate last braked: the plan rolls on at a creep (:meth:`_give_way`)."""
        self._slowing = Slowing()
        """The other vehicles' recent speeds at the gap checks (who is slowing down)."""

    @property
    def events(self) -> list[dict]:
        """VFE refinement events so far."""
        return self.vfe.events

    def take_events(self) -> list[dict]:
        """VFE, re-entry and unstick events since the last call (in the run's events.jsonl as ``controller_event``)."""
        self._sent = min(self._sent, len(self.vfe.events))
        new = self.vfe.events[self._sent:] + self.behaviour.events
        self._sent = len(self.vfe.events)
        self.behaviour.events = []
        return list(new)

    def reset(self, obs: Observation) -> None:
        """Forget the plan, the last transition and the behaviour's untaken events (the refined model is kept).

        The events go: those of decisions before a reset (the process's warm-up) are not the next run's.
        """
        self.behaviour.events = []
        self._steps = self.cfg.steps(obs.dt)
        self.plan = np.zeros((self._steps.horizon * self._steps.plan_step, 2))
        self.prev_action = np.zeros(2)
        self.prev_ego = None
        self._slowing = Slowing()
        self._waiting = self._creeping = False
        self.behaviour.reset()

    def act(self, obs: Observation) -> Action:
        """One decision: VFE update, candidate rollouts, argmin/softmax of G."""
        cfg = self.cfg
        trained = getattr(self.pred.pred, "dt", None)
        if trained is not None and abs(float(trained) - float(obs.dt)) > 1e-9:
            self._resample(float(obs.dt))
        ego, p = ego_of(obs), params_of(obs)
        goal = np.asarray(obs.goal, dtype=float)
        if self.prev_ego is not None:
            self.vfe.observe(self.prev_ego, self.prev_action, ego, goal, p, obs.dt, obs.step)
        self.prev_ego = ego
        if cfg.hold_when_parked and (a := hold(obs, ego, p)) is not None:
            a = self._command(a, p)
            self.prev_action = a
            return Action(float(a[0]), float(a[1]))
        if (st := cfg.steps(obs.dt)) != self._steps:  # another period than the last: the plan in its counts
            self._steps = st
            self.plan = np.zeros((st.horizon * st.plan_step, 2))
        k = self._steps.plan_step
        dt = k * obs.dt
        goal, pref = self.behaviour.plan_for(ego, goal, obs, float(self.vfe.gains[1]))
        scene = Scene.from_observation(obs, pref.max_others, dt, goal)
        cap = None
        if obs.goal_kind == "exit":
            a, cap = self._give_way(obs, ego, p)
            if a is not None:
                return a
        # Σ(S) from the predictor, scaled by what the VFE monitor learned; per planning step the variance
        # of k control periods
        noise_scale2 = (self.vfe.planning_noise_std / np.maximum(self.vfe.noise_std0, 1e-9)) ** 2 * k
        gains = self.vfe.gains
        c = generate(ego, goal, scene, p, obs.dt, self.plan[::k], self.rng, self.pred, gains, noise_scale2, cfg,
                     self._steps.requery)
        # −log p(a_0 | S_0; φ) of the action the plant gets: the predictor models the vehicle's action
        first = c.actions[:, 0] * gains if cfg.invert_gains else c.actions[:, 0]
        prior_nll = action_nll(first, c.prior_mean, c.prior_std)
        res = expected_free_energy(c.states, c.actions, self.prev_action, scene, pref, cfg.efe, c.noise_var,
                                   prior_nll, float(gains[1]), Heading.of(c.states, *c.heading),
                                   (c.blocks.cruise, c.feedback))
        self.last = res
        self.last_rollout = (c.actions, c.states)
        idx, seq = self._select(res.G, c)
        if idx == c.blocks.stop and cfg.selection == "argmin":
            a = self._command(braking_action(ego, p, obs.dt), p)  # the stop candidate, at the control period
        else:
            a = np.clip(seq[0], p.action_low, p.action_high)
        if cap is not None and a[0] > cap:  # giving way: rolling on at a creep
            a = np.array([cap, a[1]])
        fine = np.repeat(seq, k, axis=0)
        self.plan = np.concatenate([fine[1:], fine[-1:]], 0)
        self.prev_action = a
        # the intended path goes out with the command: the other AVs plan around it (cosim.core.bus.Vehicle.plan)
        path = tuple(map(tuple, c.states[idx, :MAX_PLAN][:, (0, 1, 4)].tolist())) if cfg.share_plan else ()
        return Action(float(a[0]), float(a[1]), path, dt if path else 0.0)

    def _resample(self, period: float) -> None:
        """Run the predictor at ``period`` [s], an integer multiple of its training period, else PeriodMismatch.

        :class:`controllers.predictor.Resampled` (docs/predictor.md): the action held for the whole period,
        the state noise of as many training periods; the VFE monitor starts from that noise.
        """
        from controllers.predictor.resample import Resampled, multiple

        base = self.pred.pred.pred if isinstance(self.pred.pred, Resampled) else self.pred.pred
        if multiple(period, float(base.dt)) is None:
            raise PeriodMismatch(f"the predictor was trained at a {float(base.dt):g} s period, the run steps "
                                 f"{period:g} s (not an integer multiple: train one at the run's step length)")
        self.pred = NumpyPredictor(base if abs(float(base.dt) - period) <= 1e-9 else Resampled(base, period))
        self.vfe = VFEMonitor(self.pred.state_noise_std, self.cfg.vfe, self.pred if self.cfg.vfe.refine_predictor
                              else None)

    def _give_way(self, obs: Observation, ego: np.ndarray, p: Any) -> tuple[Action | None, float | None]:
        """Braking while a crossing vehicle's gap is too short (:mod:`controllers.aif.junction`), else None.

        And the most throttle command the plan may take (None: any): while the AV gives way to a conflict it
        has braked for and need not brake yet, it rolls on at no more than :data:`junction.CREEP_SPEED`.
        """
        decel = self._slowing.update(obs)  # every step: the window of speeds stays whole
        # no junction ahead (a plain road): no one crosses, and the tracks are not needed
        tracks = tracks_of(obs, decel) if obs.place.junction_ahead >= 0.0 else []
        w = must_yield(ego, np.asarray(obs.goal, dtype=float), tracks, p, self.cfg.pref.other_growth,
                       obs.place.junction_ahead)
        v = math.hypot(float(ego[2]), float(ego[3]))
        thr = None if w is None else brake_for(w[2], v, p, obs.dt)
        if w is None:
            self._waiting = self._creeping = False
            return None, None
        if thr is None:
            self._waiting = False
            return None, (float(self._command(np.array([creep_for(v, p, obs.dt), 0.0]), p)[0]) if self._creeping
                          else None)
        self._creeping = True
        if not self._waiting:
            self.behaviour.events.append({"kind": "give_way", "step": obs.step, "conflict_in_s": round(w[1], 3)})
        self._waiting = True
        a = self._command(np.array([thr, 0.0]), p)
        self.prev_action = a
        return Action(float(a[0]), float(a[1])), None

    def _command(self, intended: np.ndarray, p: Any) -> np.ndarray:
        """The command that gives the plant ``intended`` under the VFE monitor's gains (``invert_gains``).

        ``intended`` over the gains, clipped to the command bounds; ``intended`` itself while the gains are 1.
        """
        g = self.vfe.gains
        if not self.cfg.invert_gains or (g == 1.0).all():
            return intended
        return np.clip(intended / g, p.action_low, p.action_high)

    def _select(self, G: np.ndarray, c: Candidates) -> tuple[int, np.ndarray]:
        """The chosen candidate's row (its path is sent along) and the action sequence to follow."""
        idx = int(np.argmin(G))
        if self.cfg.selection == "argmin":
            return idx, c.actions[idx]
        q = policy_posterior(G, self.cfg.efe.gamma)
        if self.cfg.selection == "sample":
            idx = int(self.rng.choice(c.blocks.total, p=q))
            return idx, c.actions[idx]
        return idx, np.einsum("b,btk->tk", q, c.actions)
