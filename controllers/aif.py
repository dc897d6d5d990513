"""Active-inference controller (paper §III-C, eq. 26–34, Algorithm 1 lines 13–15).

Each decision:

1. **VFE** (eq. 28): the transition that just happened is scored against the generative model; past a
   threshold the model is refined online in bounded time (:mod:`controllers.vfe`).
2. **Candidates** (eq. 27): ``n_prior`` action sequences sampled from the predictor's action
   distribution ``p(a | S; φ)``, re-queried along each rollout every ``requery`` steps (the MLP runs
   ``⌈T / requery⌉`` times per decision, batched over all candidates), plus ``n_local`` perturbations of
   the previous plan (receding horizon warm start), the plan itself, a hard stop, and six held
   full-lock/straight creeping manoeuvres (so that multi-point turns can start).
3. **Rollouts** through the bicycle model (:func:`cosim.core.dynamics.step`, the AV's parameters, the
   VFE-refined action gains), state noise Σ propagated as diagonal variances.
4. **EFE** (eq. 32–34, :mod:`controllers.efe`): ``G = Σ_τ risk + λ_amb ambiguity + λ_prior (−log p(a|S;φ))``.
5. **Action**: the policy posterior ``q(π) = softmax(−γ G)``; act on its argmin, a sample, or its mean
   sequence (``selection``); the first action is applied, the rest warm-starts the next decision.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numba import njit

from controllers.base import Action, Controller, ego_of, params_of, register, warm_up
from controllers.efe import EFEConfig, EFEResult, action_nll, expected_free_energy, policy_posterior
from controllers.reward import HOLD_TOL, Heading, PreferenceConfig, Scene, in_spot, road_frame
from controllers.vfe import VFEConfig, VFEMonitor
from cosim.core.bus import MAX_PLAN, Observation
from cosim.core.dynamics import VehicleParams, braking_action, speed_one, wrap_angle
from cosim.core.frames import enu_to_lot


@dataclass(frozen=True)
class AIFConfig:
    """AIF controller settings (docs/controllers.md gives the reasons for the defaults)."""

    horizon: int = 20
    """Planning horizon T [planning steps] (T · plan_step · dt seconds)."""
    plan_step: int = 2
    """Control periods per planning step: rollouts advance ``plan_step · dt`` per step and hold each action
    that long, so a horizon of T steps looks ``plan_step`` times further for the same cost."""
    n_prior: int = 48
    """Candidates sampled from the predictor's action distribution."""
    n_local: int = 40
    """Candidates around the previous plan."""
    requery: int = 4
    """Query the predictor every this many planning steps along each candidate (its action is held in between)."""
    local_std: tuple[float, float] = (2.0, 0.35)
    """Std of the perturbations of the previous plan (throttle [m/s²], steer [rad])."""
    local_corr: float = 0.8
    """AR(1) correlation of successive perturbations [-]."""
    prior_scale: float = 1.0
    """Scale of the predictor's std when sampling candidates (1: the predictor's own) [-]."""
    primitive_speeds: tuple[float, ...] = (0.4, 1.2)
    """Target speeds of the manoeuvre candidates [m/s] (slow ones to creep the last metre)."""
    two_phase: bool = True
    """Add the two-phase manoeuvres (one direction, then the other) to the candidates."""
    selection: Literal["argmin", "sample", "average"] = "argmin"
    """argmin G, a sample of q(π), or the q(π)-weighted mean sequence."""
    cruise_fractions: tuple[float, ...] = (1.0, 0.75, 0.5, 0.25)
    """Exits only: target speeds of the cruise candidates as fractions of the cruise speed ``v_c``
    (``PreferenceConfig.cruise_speed``, capped by the vehicle's maximum) [-]."""
    cruise_offsets: tuple[float, ...] = (0.0, 1.2, -1.2, 2.5, -2.5)
    """Exits only: lateral targets of the cruise candidates [m], relative to the AV's current offset
    from the segment's centre line (0: keep it; positive: drift left), plus one toward the centre;
    clipped to the segment's width. Each is tracked closed-loop inside the rollout (pure pursuit)."""
    share_plan: bool = True
    """Send the chosen rollout's poses with each command (``Command.plan``, at most ``MAX_PLAN`` of them): the
    other AVs' controllers then predict this AV along its intended path as well as at constant velocity
    (docs/controllers.md)."""
    hold_when_parked: bool = True
    """Once in the spot (issue 4's test) brake and stay: Algorithm 1 line 13 runs *until* parked."""
    reentry: bool = True
    """Spots only: an AV that has got nowhere near its spot without being in it (askew, or off to one side)
    for ``reentry_after`` seconds, or anywhere else for ``reentry_far_after`` seconds, pulls out to a staging
    pose on the spot's axis, ``reentry_distance`` out in the aisle, and then enters again
    (docs/controllers.md): the pull-out-and-re-enter is longer than the planning horizon, so the planner
    alone does not find it."""
    reentry_after: float = 3.0
    """Seconds within ``reentry_still`` of one place, within ``reentry_radius`` of the spot, before re-entering [s]."""
    reentry_still: float = 0.3
    """Moving less than this far from where it was counts as getting nowhere for the re-entry trigger [m]:
    an AV at rest, or one fidgeting back and forth at ±0.25 m/s (seen in the runs), but not one creeping in."""
    reentry_radius: float = 3.0
    """Distance of the AV's centre from the spot's centre within which getting nowhere triggers a re-entry [m]."""
    reentry_distance: float = 6.0
    """Staging pose: this far from the spot's centre toward the aisle, on its axis [m] (a 5.5 m space and
    an 8 m aisle: a 4.5 m car there is clear of the space and of the opposite row)."""
    reentry_reached: tuple[float, float] = (0.6, 10.0)
    """The staging pose counts as reached within this position [m] and axis heading [deg] error (any speed)."""
    reentry_timeout: float = 10.0
    """Give up the staging pose after this long and head for the spot again [s]."""
    reentry_far_after: float = 8.0
    """Farther than ``reentry_radius`` from the spot: seconds of getting nowhere before heading for the staging
    pose all the same [s]. An AV wedged in a wrong space or askew in the aisle sits in a local minimum of the
    spot's funnel (every way out first moves it away from the spot's axis); longer than ``reentry_after``
    because far from the spot getting nowhere is mostly waiting for another car to pass."""
    approach_row: float = 2.75
    """Spots only: an AV whose centre is less than this far in front of its spot's centre along the spot's axis
    (half the 5.5 m space: in the spot's row of spaces) and farther than ``approach_lateral`` to the side of
    the axis, or in the opposite row (``approach_aisle``), heads for the staging pose first: out of the row,
    down the aisle [m] (0: off). Driving along a row through free spaces toward the spot ends against the
    first parked car in the way (docs/controllers.md)."""
    approach_lateral: float = 4.5
    """Farther than this from the spot's axis [m] (one 3 m space and a half) counts as off to the side for
    ``approach_row``: the AV would have to cross at least one other space to reach its own."""
    approach_aisle: float = 8.0
    """The aisle's width [m]: farther than ``approach_row + approach_aisle`` in front of the spot's centre the AV is
    in the opposite row of spaces and heads for the staging pose first as well."""
    reentry_lateral: float = 1.0
    """``PreferenceConfig.lateral`` while heading for a staging pose [-]: a plain distance. The spot's funnel
    (``lateral`` = 3) lines a car up with the space's sides; a staging pose is out in the aisle, and with the
    funnel backing out of a space at an angle first moves the car off the staging pose's axis, so it scored
    worse than standing still (parking-6x4 seed 83: four re-entries, none reached)."""
    unstick: bool = True
    """Spots only: an AV that has not moved more than ``unstick_still`` for ``unstick_after`` seconds,
    plus ``unstick_stagger`` for every AV in view with a smaller id, plans for ``unstick_time`` seconds
    without the growing margin to vehicles that may move (``PreferenceConfig.other_growth``): two AVs
    that each padded the other by it stood facing each other for the rest of the episode
    (docs/controllers.md)."""
    unstick_still: float = 0.5
    """Moving less than this far from where it was counts as not getting anywhere [m]."""
    unstick_after: float = 5.0
    """Seconds without getting anywhere before the first AV in id order drops the growing margin [s]."""
    unstick_stagger: float = 2.0
    """Extra seconds per AV in view with a smaller id, so that one AV moves first [s]."""
    unstick_time: float = 3.0
    """How long the growing margin stays off once dropped [s]."""
    pref: PreferenceConfig = field(default_factory=PreferenceConfig)
    """Preference C_β (eq. 29–31)."""
    efe: EFEConfig = field(default_factory=lambda: EFEConfig(gamma=0.5, terminal=10.0))
    """EFE weights and the policy precision γ."""
    vfe: VFEConfig = field(default_factory=VFEConfig)
    """Prediction-error monitor and online refinement."""

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.n_prior < 1 or self.n_local < 0 or self.requery < 1 or self.plan_step < 1:
            raise ValueError(f"AIFConfig: horizon, n_prior, requery, plan_step >= 1 and n_local >= 0 required: {self}")


class NumpyPredictor:
    """Adapts a predictor (numpy fake or torch ``MotionPredictor``) to numpy in, numpy out.

    For a ``MotionPredictor`` with the ``goal-frame/1`` features and an MLP encoder, :meth:`heads` computes
    the features in numpy and runs only the encoder's matmuls in torch, from copies of its weights
    (:meth:`sync` copies them again after a refinement): the module's own call costs ≈ 0.7 ms at
    batch ≈ 100 on this machine (per-op overhead), this ≈ 0.2 ms; the matmuls stay in torch because
    numpy's OpenBLAS threads, which a controller cannot limit without another dependency, made
    decisions 10× slower on a loaded 2-core machine. ``tests/test_aif_run.py`` checks both agree.
    """

    def __init__(self, pred: Any) -> None:
        self.pred = pred
        self._torch = hasattr(pred, "parameters")  # a torch.nn.Module takes and returns tensors
        self._layers: list[tuple[Any, Any]] | None = None
        if self._torch:
            self.sync()

    def sync(self) -> None:
        """Copy the torch module's weights into the numpy fast path (or disable it if it does not fit)."""
        self._layers = None
        self._bufs: dict[int, tuple[Any, np.ndarray, list[Any], np.ndarray]] = {}
        try:
            import torch
            from torch import nn

            from controllers.predictor.model import FEATURES, POS_SCALE, SPEED_SCALE
        except ImportError:
            return
        mods = list(getattr(self.pred, "encoder", []))
        lin = [m for m in mods if isinstance(m, nn.Linear)]
        acts = {type(m) for m in mods[1::2]}
        # in place, on the layer's own output tensor (NumpyPredictor._buffers)
        fns = {nn.SiLU: functools.partial(nn.functional.silu, inplace=True), nn.ReLU: torch.relu_}
        if (FEATURES != "goal-frame/1" or not lin or len(mods) != 2 * len(lin) - 1
                or len(acts) > 1 or not acts <= fns.keys()):
            return
        self._act = fns[acts.pop()] if acts else None
        self._scales = (float(POS_SCALE), float(SPEED_SCALE))
        self._layers = [(m.weight.detach().T.contiguous().float(), m.bias.detach().float()) for m in lin]
        c = self.pred.config
        self._half = self.pred.half_range.detach().numpy().astype(np.float64)
        self._frac = (float(c.sigma_floor), float(1.0 - 2 * c.reg_eps - c.sigma_floor))
        self._hetero = float(c.noise_log_range) if c.heteroscedastic else 0.0
        self._log_noise = self.pred.log_noise_std.detach().numpy().astype(np.float64)

    def _buffers(self, n: int) -> tuple[Any, np.ndarray, list[Any], np.ndarray]:
        """The tensors of one batch size ``n``, allocated once: features, each layer's output, numpy views.

        :meth:`heads` copies its results out of them; :meth:`sync` drops them.
        """
        bufs = self._bufs.get(n)
        if bufs is None:
            import torch

            if len(self._bufs) >= 8:
                self._bufs.clear()
            feat = torch.empty((n, 9), dtype=torch.float32)
            outs = [torch.empty((n, w.shape[1]), dtype=torch.float32) for w, _ in self._layers]
            bufs = self._bufs[n] = (feat, feat.numpy(), outs, outs[-1].numpy())
        return bufs

    def heads(self, states: np.ndarray, goals: np.ndarray,
              noise: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Action mean and std ``[B, 2]`` and the per-state plant noise std Σ^½(S) ``[B, 5]`` (or ``None``)."""
        states = np.asarray(states, dtype=float)
        goals = np.asarray(goals, dtype=float)
        if self._layers is not None:
            import torch

            # the matmuls in torch: its thread count is set, OpenBLAS's is not. No autograd to switch off:
            # the weights are detached copies and the features come from numpy
            t, feat, outs, out = self._buffers(len(states))
            _goal_frame_features(np.ascontiguousarray(states), np.ascontiguousarray(goals), *self._scales, feat)
            for (w, b), o in zip(self._layers, outs, strict=True):
                torch.addmm(b, t, w, out=o)
                if o is not outs[-1]:
                    self._act(o)
                t = o
            mean, std = np.empty((len(out), 2)), np.empty((len(out), 2))
            _action_heads(out, self._half, *self._frac, mean, std)
            if not noise:
                return mean, std, None
            h = out[:, 4:9].astype(float)
            log_n = self._log_noise + (self._hetero * np.tanh(h / self._hetero) if self._hetero else 0.0)
            return mean, std, np.exp(log_n)
        m, s = self.action_distribution(states, goals)
        if not noise:
            return m, s, None
        if self._torch:
            import torch

            n = self.pred.noise_std(torch.as_tensor(states, dtype=torch.float32),
                                    torch.as_tensor(goals, dtype=torch.float32)).numpy().astype(float)
        elif hasattr(self.pred, "noise_std"):
            n = np.asarray(self.pred.noise_std(states, goals), dtype=float)
        else:
            n = np.broadcast_to(self.state_noise_std, (len(states), 5))
        return m, s, n

    def action_distribution(self, states: np.ndarray, goals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std ``[B, 2]``."""
        if not self._torch:
            m, s = self.pred.action_distribution(states, goals)
            return np.asarray(m, dtype=float), np.asarray(s, dtype=float)
        import torch

        m, s = self.pred.action_distribution(torch.as_tensor(np.array(states), dtype=torch.float32),
                                             torch.as_tensor(np.array(goals), dtype=torch.float32))
        return m.numpy().astype(float), s.numpy().astype(float)

    @property
    def state_noise_std(self) -> np.ndarray:
        """Σ^½ ``[5]`` (the base level of a heteroscedastic model)."""
        s = self.pred.state_noise_std
        return np.asarray(s.numpy() if hasattr(s, "numpy") else s, dtype=float)

    def refine(self, states: np.ndarray, actions: np.ndarray, nxt: np.ndarray, goals: np.ndarray,
               steps: int = 1) -> Any:
        """The predictor's own fine-tune on observed transitions (when it has one); re-syncs the fast path."""
        from controllers.predictor.train import refine

        out = refine(self.pred, states, actions, nxt, goals, steps=steps)
        if self._torch:
            self.sync()
        return out


class Dwell:
    """How long a vehicle has stayed within ``radius`` of one place ("got nowhere"), from its poses over time."""

    def __init__(self, radius: float) -> None:
        self.radius = radius
        self._since: tuple[float, float, float] | None = None

    def update(self, t: float, state: np.ndarray) -> float:
        """Seconds since the vehicle was last more than ``radius`` from where it has been since then."""
        s = self._since
        if s is None or math.hypot(state[0] - s[1], state[1] - s[2]) > self.radius:
            self.reset(t, state)
        return t - self._since[0]

    def reset(self, t: float | None = None, state: np.ndarray | None = None) -> None:
        """Start again (from ``state`` at ``t``, or at the next :meth:`update`)."""
        self._since = None if t is None else (t, float(state[0]), float(state[1]))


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
        self._n_fine = self.cfg.horizon * self.cfg.plan_step
        self.plan = np.zeros((self._n_fine, 2))
        """The chosen sequence at the control period (each planning step's action repeated)."""
        self.prev_action = np.zeros(2)
        self.prev_ego: np.ndarray | None = None
        self.last: EFEResult | None = None
        """The EFE terms of the last decision (for inspection and tests)."""
        self._sent = 0
        self.last_rollout: tuple[np.ndarray, np.ndarray] | None = None
        self._events: list[dict] = []
        self._near_still = Dwell(self.cfg.reentry_still)
        """How long the AV has got nowhere near its spot (re-entry trigger)."""
        self._staging: tuple[np.ndarray, float] | None = None
        """The staging pose of a re-entry under way, and when it is given up."""
        self._still = Dwell(self.cfg.unstick_still)
        """How long the AV has got nowhere (unstick trigger)."""
        self._unstuck_until = -np.inf
        self._pref_unstuck = dataclasses.replace(self.cfg.pref, other_growth=0.0)
        """The preference while unsticking (built once, not per decision)."""

    @property
    def events(self) -> list[dict]:
        """VFE refinement events so far."""
        return self.vfe.events

    def take_events(self) -> list[dict]:
        """VFE, re-entry and unstick events since the last call (in the run's events.jsonl as ``controller_event``)."""
        self._sent = min(self._sent, len(self.vfe.events))
        new = self.vfe.events[self._sent:] + self._events
        self._sent = len(self.vfe.events)
        self._events = []
        return list(new)

    def reset(self, obs: Observation) -> None:
        """Forget the plan and the last transition (the refined model is kept)."""
        self.plan = np.zeros((self._n_fine, 2))
        self.prev_action = np.zeros(2)
        self.prev_ego = None
        self._near_still.reset()
        self._staging = None
        self._still.reset()
        self._unstuck_until = -np.inf

    def preference(self, ego: np.ndarray, obs: Observation) -> PreferenceConfig:
        """The preference for this decision: ``cfg.pref``, or without the growing margin while unsticking.

        See ``AIFConfig.unstick``.
        """
        c = self.cfg
        if not c.unstick or obs.goal_kind != "spot":
            return c.pref
        t = float(obs.t)
        stuck_for = self._still.update(t, ego)
        if t < self._unstuck_until:
            return self._pref_unstuck
        before = sum(1 for o in obs.others if o.kind == "av" and o.id < obs.av)
        if stuck_for >= c.unstick_after + c.unstick_stagger * before - 1e-9:
            self._still.reset(t, ego)
            self._unstuck_until = t + c.unstick_time
            self._events.append({"kind": "unstick", "step": obs.step, "until": round(self._unstuck_until, 3)})
            return self._pref_unstuck
        return c.pref

    def subgoal(self, ego: np.ndarray, goal: np.ndarray, obs: Observation) -> np.ndarray:
        """The pose to plan toward now: ``goal``, or its staging pose.

        The staging pose during a re-entry or an approach via the aisle (``AIFConfig.reentry``,
        ``AIFConfig.approach_row``).
        """
        c = self.cfg
        if not c.reentry or obs.goal_kind != "spot":
            return goal
        t = float(obs.t)
        if self._staging is not None:
            stage, until = self._staging
            if t < until and not in_spot(ego, stage, c.reentry_reached[0], c.reentry_reached[1], np.inf):
                return stage
            self._staging = None
            self._events.append({"kind": "reentry_end", "step": obs.step, "reached": t < until})
        ahead, side, _ = enu_to_lot(tuple(goal), ego[0], ego[1], ego[4])  # the AV's centre in the spot's frame
        in_row = c.approach_row > 0 and (ahead > -c.approach_row and abs(side) > c.approach_lateral
                                         or ahead < -c.approach_row - c.approach_aisle)
        dist = float(np.hypot(ego[0] - goal[0], ego[1] - goal[1]))
        near = dist <= c.reentry_radius
        still = self._near_still.update(t, ego)
        if in_row:
            cause = "row"
        elif still >= (c.reentry_after if near else c.reentry_far_after) - 1e-9:
            cause = "near" if near else "far"
        else:
            return goal
        self._near_still.reset()
        stage = goal - np.array([c.reentry_distance * np.cos(goal[2]), c.reentry_distance * np.sin(goal[2]), 0.0])
        self._staging = (stage, t + c.reentry_timeout)
        self._events.append({"kind": "reentry_start", "step": obs.step, "staging": stage.round(3).tolist(),
                             "position_error_m": round(dist, 3), "cause": cause})
        return stage

    def act(self, obs: Observation) -> Action:
        """One decision: VFE update, candidate rollouts, argmin/softmax of G."""
        cfg = self.cfg
        ego = ego_of(obs)
        p = params_of(obs)
        goal = np.asarray(obs.goal, dtype=float)
        if self.prev_ego is not None:
            self.vfe.observe(self.prev_ego, self.prev_action, ego, goal, p, obs.dt, obs.step)
        self.prev_ego = ego
        if cfg.hold_when_parked and obs.goal_kind == "spot" and in_spot(ego, goal, *HOLD_TOL):
            a = braking_action(ego, p, obs.dt)
            self.prev_action = a
            return Action(float(a[0]), float(a[1]))

        T, k, rq = cfg.horizon, cfg.plan_step, cfg.requery
        dt = k * obs.dt
        pref = self.preference(ego, obs)
        sub = self.subgoal(ego, goal, obs)
        if sub is not goal:  # a staging pose out in the aisle, not the space
            pref = dataclasses.replace(pref, lateral=cfg.reentry_lateral)
        goal = sub
        scene = Scene.from_observation(obs, pref.max_others, dt, goal)
        low, high = p.action_low, p.action_high
        K, L = cfg.n_prior, cfg.n_local
        prims = _primitives(p.max_steer, T, cfg.primitive_speeds, cfg.two_phase)  # [M, T, 2]: target speed, steer
        P0 = K + 2 + L
        C0 = P0 + len(prims)
        cruise = _cruise_targets(ego, scene, p, cfg) if scene.walls is not None else np.zeros((0, 2))
        B = C0 + len(cruise)
        plan = self.plan[::k]  # [T, 2] at the planning step
        acts = np.zeros((B, T, 2))
        acts[P0:C0, :, 1] = prims[:, :, 1]
        # local candidates: the plan (row K), a hard stop (row K+1), perturbations of the plan
        acts[K] = plan
        _perturb(_ar1(T, cfg.local_corr), self.rng.standard_normal((L, T, 2)), plan, np.asarray(cfg.local_std),
                 low, high, acts, K + 2)
        # prior candidates: sampled from p(a | S; φ) block by block, during the rollout
        n_blocks = -(-T // rq)
        xi = self.rng.standard_normal((n_blocks, K, 2)) * cfg.prior_scale
        xi[:, 0] = 0.0  # the predictor's mean action sequence
        gains = self.vfe.gains
        # Σ(S) from the predictor along each rollout, scaled by what the VFE monitor learned; per planning
        # step the variance of k control periods
        noise_scale2 = (self.vfe.noise_std / np.maximum(self.vfe.noise_std0, 1e-9)) ** 2 * k
        states = np.empty((B, T, 5))
        # the predictor at the current state (batch 1): the first action's prior for every candidate and
        # Σ(S_0) along every rollout (see docs/controllers.md)
        mean0, std0, n0 = self.pred.heads(ego[None], goal[None])
        std0 = np.maximum(std0, 1e-3)
        if scene.walls is not None:
            # a road segment: the lot-trained Σ(S) extrapolates (it grows with the distance to the goal,
            # ×5 on v_y from 50 to 95 m at 13 m/s); use its base level, which the VFE monitor still scales
            n0 = np.minimum(n0, self.pred.state_noise_std)
        noise_var = (n0**2 * noise_scale2)[0]  # [5]: the same at every state of every rollout
        goals = np.repeat(goal[None], K, 0)  # contiguous: the predictor's features take it as it is
        # the bicycle model of cosim.core.dynamics.step, kept as (x, y, v, h) along the rollout (the same
        # arithmetic without rebuilding [vx, vy] every step; tests/test_aif_run.py compares the two)
        x, y, v, h = xyvh = np.empty((4, B))
        xyvh.T[:] = ego[0], ego[1], speed_one(ego), ego[4]
        # the rollout's constants, in the order _advance takes them
        model = (*map(float, (gains[0], gains[1], p.max_accel, p.max_steer, p.wheelbase / 2, dt, 0.5 * (dt - obs.dt))),
                 k > 1, *map(float, (p.max_reverse_speed, p.max_speed, max(dt, 0.5))))
        prim_v = np.ascontiguousarray(prims[:, :, 0])
        for t0 in range(0, T, rq):
            t1 = min(T, t0 + rq)
            # prior candidates: the predictor on their own states (batch K), its action held for the block
            if t0 == 0:
                mean, std = (np.repeat(q, K, axis=0) for q in (mean0, std0))
            else:
                mean, std = self.pred.heads(_as_states(x, y, v, h, K), goals, noise=False)[:2]
            _sample_block(mean, std, xi[t0 // rq], low, high, acts, t0, t1)
            # every candidate but the cruise ones knows its actions (or its closed loop) for the block
            _advance(x, y, v, h, acts, states, 0, C0, t0, t1, K + 1, P0, prim_v, *model)
            if len(cruise):  # the cruise candidates steer by where they are: one step at a time
                for t in range(t0, t1):
                    acts[C0:, t] = _cruise_action(x[C0:], y[C0:], v[C0:], h[C0:], cruise, scene, p, dt)
                    _advance(x, y, v, h, acts, states, C0, B, t, t + 1, -1, B, prim_v, *model)
        prior_nll = action_nll(acts[:, 0], mean0, std0)  # −log p(a_0 | S_0; φ)
        ch, sh = _velocities(states)  # the speeds in states[..., 2] become (vx, vy)
        res = expected_free_energy(states, acts, self.prev_action, scene, pref, cfg.efe,
                                   noise_var, prior_nll, float(gains[1]), Heading.of(states, ch, sh))
        self.last = res
        self.last_rollout = (acts, states)
        """Candidates ``[B, T, 2]`` and their predicted means ``[B, T, 5]`` of the last decision."""
        idx = int(np.argmin(res.G))
        if cfg.selection == "argmin":
            seq = acts[idx]
        else:
            q = policy_posterior(res.G, cfg.efe.gamma)
            if cfg.selection == "sample":
                idx = int(self.rng.choice(B, p=q))
                seq = acts[idx]
            else:
                seq = np.einsum("b,btk->tk", q, acts)  # the path sent along is the argmin's
        if idx == K + 1 and cfg.selection == "argmin":
            a = braking_action(ego, p, obs.dt)  # the stop candidate, at the control period
        else:
            a = np.clip(seq[0], low, high)
        fine = np.repeat(seq, k, axis=0)
        self.plan = np.concatenate([fine[1:], fine[-1:]], 0)
        self.prev_action = a
        # the intended path goes out with the command: the other AVs plan around it (cosim.core.bus.Vehicle.plan)
        path = tuple(map(tuple, states[idx, :MAX_PLAN][:, (0, 1, 4)].tolist())) if cfg.share_plan else ()
        return Action(float(a[0]), float(a[1]), path, dt if path else 0.0)


@njit(cache=True)
def _action_heads(h, half, lo, span, mean, std):  # pragma: no cover
    """The action heads from the encoder's output ``h`` ``[B, ≥4]`` (float32), compiled.

    ``mean = h[:, :2] · half`` and ``std = (lo + span · sigmoid(h[:, 2:4])) · half``, in float64 after an
    exact widening, in the operations and order of the numpy version this replaced.
    """
    for b in range(h.shape[0]):
        for j in range(2):
            mean[b, j] = np.float64(h[b, j]) * half[j]
            std[b, j] = (lo + span / (1.0 + math.exp(-np.float64(h[b, 2 + j])))) * half[j]


@njit(cache=True)
def _goal_frame_features(s, g, pos, spd, out):  # pragma: no cover
    """The ``goal-frame/1`` features of states ``s`` ``[B, 5]`` toward goals ``g`` ``[B, 3]``, compiled.

    Written into ``out`` ``[B, 9]`` (float32): the predictor's features, computed in float64 in the
    operations and order of the numpy version this replaced and rounded once, as its ``astype`` did.
    """
    for b in range(s.shape[0]):
        dx, dy = s[b, 0] - g[b, 0], s[b, 1] - g[b, 1]
        cg, sg = math.cos(g[b, 2]), math.sin(g[b, 2])
        ch, sh = math.cos(s[b, 4]), math.sin(s[b, 4])
        rel = s[b, 4] - g[b, 2]
        dist = math.sqrt(dx * dx + dy * dy + 1e-12)
        bx, by = -(ch * dx + sh * dy), -(-sh * dx + ch * dy)
        far = dist > 1e-6
        safe = dist if far else 1.0
        out[b, 0] = (cg * dx + sg * dy) / pos
        out[b, 1] = (-sg * dx + cg * dy) / pos
        out[b, 2] = math.cos(rel)
        out[b, 3] = math.sin(rel)
        out[b, 4] = (s[b, 2] * ch + s[b, 3] * sh) / spd
        out[b, 5] = (-s[b, 2] * sh + s[b, 3] * ch) / spd
        out[b, 6] = bx / safe if far else 1.0
        out[b, 7] = by / safe if far else 0.0
        out[b, 8] = dist / pos


@njit(cache=True)
def _as_states(x, y, v, h, n):  # pragma: no cover
    """:func:`cosim.core.dynamics.make_state` of the first ``n`` rollouts' ``(x, y, v, h)``, compiled: ``[n, 5]``."""
    out = np.empty((n, 5))
    for b in range(n):
        out[b, 0], out[b, 1], out[b, 4] = x[b], y[b], h[b]
        out[b, 2], out[b, 3] = v[b] * math.cos(h[b]), v[b] * math.sin(h[b])
    return out


@njit(cache=True)
def _sample_block(mean, std, xi, low, high, acts, t0, t1):  # pragma: no cover
    """Prior candidates' actions for planning steps ``t0:t1``: ``clip(mean + max(std, 1e-3) · ξ)``, held."""
    for b in range(mean.shape[0]):
        for j in range(2):
            a = min(max(mean[b, j] + max(std[b, j], 1e-3) * xi[b, j], low[j]), high[j])
            for t in range(t0, t1):
                acts[b, t, j] = a


@njit(cache=True)
def _velocities(states):  # pragma: no cover
    """Speeds ``states[..., 2]`` → ``(vx, vy)`` in place; returns ``cos h``, ``sin h`` ``[B, T]``."""
    B, T = states.shape[0], states.shape[1]
    ch, sh = np.empty((B, T)), np.empty((B, T))
    for b in range(B):
        for t in range(T):
            c, s = math.cos(states[b, t, 4]), math.sin(states[b, t, 4])
            v = states[b, t, 2]
            ch[b, t], sh[b, t] = c, s
            states[b, t, 2], states[b, t, 3] = v * c, v * s
    return ch, sh


@njit(cache=True)
def _advance(x, y, v, h, acts, states, r0, r1, t0, t1, stop, p0, prim_v,
             g_thr, g_steer, max_a, max_s, lr, dt, half_lag, coarse, v_rev, v_max, tau):  # pragma: no cover
    """Roll candidates ``r0:r1`` from planning step ``t0`` to ``t1``: the bicycle model, compiled.

    ``x, y, v, h`` ``[B]`` are each candidate's state now (advanced in place); ``states[b, t]`` gets
    ``(x, y, v, ·, h)`` after step ``t``. Row ``stop`` brakes to a stand, rows ``p0:`` of ``prim_v`` track
    their target speed with time constant ``tau``; their throttle is written into ``acts``. The equations
    are :func:`cosim.core.dynamics.step`'s on ``(x, y, v, h)`` with the action gains of the VFE monitor
    (``tests/test_aif_run.py`` compares the rollouts with :func:`cosim.core.dynamics.rollout`), each operation
    in the order of the numpy loop this replaced: recorded runs re-decide bit for bit (``cosim redecide``,
    docs/performance.md). ``coarse``: a planning step of ``k`` control periods. Explicit Euler over them
    travels ``k·dt_c·v + dt_c²·thr·k(k−1)/2`` on a straight line, so the step moves at the speed of its
    middle, ``v + thr·half_lag`` (``half_lag = (dt − dt_c) / 2``): a coarse step brakes, and reaches, as
    far as the plant does.
    """
    for b in range(r0, r1):
        xb, yb, vb, hb = x[b], y[b], v[b], h[b]
        steer, beta, sin_b = np.nan, 0.0, 0.0
        for t in range(t0, t1):
            if b == stop:
                acts[b, t, 0] = min(max(-vb / dt, -max_a), max_a)
                acts[b, t, 1] = 0.0
            elif b >= p0 and b - p0 < prim_v.shape[0]:
                acts[b, t, 0] = min(max((prim_v[b - p0, t] - vb) / tau, -max_a), max_a)
            thr = min(max(acts[b, t, 0] * g_thr, -max_a), max_a)
            if acts[b, t, 1] != steer:  # most candidates hold their steering for a block
                steer = acts[b, t, 1]
                beta = math.atan(0.5 * math.tan(min(max(steer * g_steer, -max_s), max_s)))
                sin_b = math.sin(beta)
            vm = vb + thr * half_lag if coarse else vb
            xb = xb + vm * math.cos(hb + beta) * dt
            yb = yb + vm * math.sin(hb + beta) * dt
            hb = (hb + vm * sin_b / lr * dt + math.pi) % (2 * math.pi) - math.pi
            vb = min(max(vb + thr * dt, -v_rev), v_max)
            states[b, t, 0] = xb
            states[b, t, 1] = yb
            states[b, t, 2] = vb
            states[b, t, 4] = hb
        x[b], y[b], v[b], h[b] = xb, yb, vb, hb


def _cruise_targets(ego: np.ndarray, scene: Scene, p: Any, cfg: AIFConfig) -> np.ndarray:
    """Cruise candidates ``[C, 2]`` for a segment: (target speed [m/s], target lateral offset [m])."""
    v_c = min(p.max_speed, cfg.pref.cruise_speed)
    lat, half = road_frame(ego[0:1], ego[1:2], scene)[4:]
    room = max(0.0, float(half[0]) - p.width / 2 - cfg.pref.boundary_margin)
    offs = sorted({round(float(np.clip(lat[0] + o, -room, room)), 3) for o in cfg.cruise_offsets} | {0.0})
    return np.array([(f * v_c, o) for f in cfg.cruise_fractions for o in offs])


def _cruise_action(x: np.ndarray, y: np.ndarray, v: np.ndarray, h: np.ndarray, targets: np.ndarray,
                   scene: Scene, p: Any, dt: float) -> np.ndarray:
    """Closed-loop (throttle, steer) ``[C, 2]`` of the cruise candidates.

    Pure pursuit of the point at the target lateral offset a look-ahead ``max(6, 0.8 v)`` ahead along the
    segment; the throttle tracks the target speed.
    """
    cx, cy, nx, ny, _, _ = road_frame(x, y, scene)
    ld = np.maximum(6.0, 0.8 * np.abs(v))
    ax, ay = cx + ny * ld, cy - nx * ld  # ahead along the road's tangent (the left normal turned right)
    cx, cy, nx, ny, _, _ = road_frame(ax, ay, scene)
    tx, ty = cx + nx * targets[:, 1], cy + ny * targets[:, 1]
    alpha = wrap_angle(np.arctan2(ty - y, tx - x) - h)
    dist = np.maximum(np.hypot(tx - x, ty - y), 1e-3)
    sin_b = np.clip(p.wheelbase * np.sin(alpha) / dist, -0.99, 0.99)  # curvature 2 sin α / d = sin β / (L/2)
    steer = np.clip(np.arctan(2.0 * np.tan(np.arcsin(sin_b))), -p.max_steer, p.max_steer)
    thr = np.clip((targets[:, 0] - v) / max(dt, 0.5), -p.max_accel, p.max_accel)
    return np.stack([thr, steer], -1)


@njit(cache=True)
def _correlate(m, e):  # pragma: no cover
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
def _perturb(m, e, plan, std, low, high, acts, r0):  # pragma: no cover
    """Rows ``r0:r0+L`` of ``acts``: ``clip(plan + w · std, low, high)`` with ``w`` :func:`_correlate` of ``e``.

    Per element the numpy expression's operations in its order (``tests/test_compiled.py``).
    """
    w = _correlate(m, e)
    for i in range(w.shape[0]):
        for t in range(w.shape[1]):
            for j in range(w.shape[2]):
                acts[r0 + i, t, j] = min(max(plan[t, j] + w[i, t, j] * std[j], low[j]), high[j])


@functools.lru_cache(maxsize=8)
def _ar1(T: int, rho: float) -> np.ndarray:
    """``[T, T]`` lower-triangular map of white noise ``e`` to a stationary AR(1) sequence of unit variance.

    ``w_0 = e_0``, ``w_t = ρ w_{t-1} + √(1-ρ²) e_t``.
    """
    i = np.arange(T)
    m = np.where(i[:, None] >= i, rho ** np.abs(i[:, None] - i) * np.sqrt(1 - rho**2), 0.0)
    m[:, 0] = rho ** i
    m.flags.writeable = False
    return m


@functools.lru_cache(maxsize=8)
def _primitives(max_steer: float, T: int, speeds: tuple[float, ...], two_phase: bool) -> np.ndarray:
    """Manoeuvres ``[M, T, 2]`` as (target speed [m/s], steer [rad]) per planning step.

    Per speed ``v``: forward or backward at ``v`` with full lock either way or straight (6), and, with
    ``two_phase``, the same for the first half of the horizon followed by the other direction with any
    of the three steerings (18 more): the start of a multi-point turn or of pulling out and re-entering a spot, which
    random samples rarely find. Their throttle tracks the target speed inside the rollout.
    """
    out = []
    for d in (s * v for v in speeds for s in (1.0, -1.0)):
        for k1 in (-1.0, 0.0, 1.0):
            out.append(np.broadcast_to((d, k1 * max_steer), (T, 2)))
            if two_phase and T >= 2:
                for k2 in (-1.0, 0.0, 1.0):
                    seq = np.empty((T, 2))
                    seq[: T // 2] = (d, k1 * max_steer)
                    seq[T // 2:] = (-d, k2 * max_steer)
                    out.append(seq)
    return np.array(out)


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
    ctrl = AIFController(seed)
    warm_up(ctrl)
    ctrl.vfe.warm_up(VehicleParams(), 0.1)
    return ctrl
