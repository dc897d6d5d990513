"""Physics-informed VAE (paper Fig. 5–6, eq. 22–25): encoder → action distribution → bicycle-model decoder.

- Encoder ``p(a'_{t-1} | S'_t, θ', l'; φ)``: an MLP on goal-relative features (:func:`goal_features`) giving
  a Gaussian over ``[throttle, steer]`` (mean, std).
- Reparameterised sample ``z = μ + σ ξ``.
- Decoder: :func:`cosim.core.dynamics.step` (the project's one bicycle model, which clips ``z`` to the bounds)
  plus learned plant noise ``ε ~ N(0, diag(Σ))``, ``Σ^{1/2} =`` :attr:`MotionPredictor.state_noise_std`.

The predictive next-state distribution is the action distribution pushed through the decoder by Monte
Carlo plus ``Σ``, summarised per dimension as a Gaussian (mean, variance); training minimises its
negative log-likelihood (the proper form of eq. 24–25). docs/predictor.md maps every symbol.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from cosim.core import dynamics as dyn
from cosim.core.dynamics import VehicleParams

FEATURES = "goal-frame/1"
"""Name and version of :func:`goal_features`; a checkpoint with another value is refused."""
FEATURE_DIM = 9
"""Length of the feature vector."""
POS_SCALE = 10.0
"""Metres per unit of the position/distance features [m]."""
SPEED_SCALE = 5.0
"""Metres per second per unit of the speed features [m/s]."""
ACTIVATIONS = {"relu": nn.ReLU, "silu": nn.SiLU}
"""Hidden-layer nonlinearities :attr:`ModelConfig.activation` may name."""


def goal_features(states: Tensor, goals: Tensor) -> Tensor:
    """Encoder input ``[B, 9]`` from states ``[B, 5]`` and goal poses ``[B, 3]`` ``(x, y, h)``.

    The goal heading is the spot axis (aisle → space, :attr:`networks.geometry.Spot.h`; the exit heading
    of a road segment). Features, all in the goal's frame so one model serves any lot or segment:
    position of the car ``(px, py) / POS_SCALE``, relative heading ``(cos, sin)(h - h_g)``, signed speed and
    lateral velocity ``/ SPEED_SCALE``, and the paper's navigation aids: direction to the goal seen from
    the car's body frame ``(cos θ', sin θ')`` and the distance ``l' / POS_SCALE``.
    """
    x, y, vx, vy, h = states.unbind(-1)
    gx, gy, gh = goals.unbind(-1)
    dx, dy = x - gx, y - gy
    cg, sg = torch.cos(gh), torch.sin(gh)
    px, py = cg * dx + sg * dy, -sg * dx + cg * dy
    rel = h - gh
    ch, sh = torch.cos(h), torch.sin(h)
    v = vx * ch + vy * sh
    v_lat = -vx * sh + vy * ch
    dist = torch.sqrt(dx * dx + dy * dy + 1e-12)
    # Direction to the goal in the body frame: rotate (-dx, -dy) by -h.
    bx, by = -(ch * dx + sh * dy), -(-sh * dx + ch * dy)
    cth = torch.where(dist > 1e-6, bx / dist, torch.ones_like(dist))
    sth = torch.where(dist > 1e-6, by / dist, torch.zeros_like(dist))
    return torch.stack(
        [
            px / POS_SCALE,
            py / POS_SCALE,
            torch.cos(rel),
            torch.sin(rel),
            v / SPEED_SCALE,
            v_lat / SPEED_SCALE,
            cth,
            sth,
            dist / POS_SCALE,
        ],
        -1,
    )


@dataclass(frozen=True)
class ModelConfig:
    """Architecture and loss weights of the VAE (stored in the checkpoint)."""

    hidden: int = 64
    """Width of each hidden layer of the encoder MLP (64 keeps batched inference under 1 ms, docs/predictor.md)."""
    layers: int = 2
    """Number of hidden layers."""
    activation: str = "relu"
    """Hidden-layer nonlinearity, a key of :data:`ACTIVATIONS` (SiLU for a checkpoint without this field)."""
    sigma_floor: float = 1e-3
    """Smallest action std, as a fraction of the half-range (keeps eq. 23's log finite)."""
    reg_eps: float = 1e-3
    """``ε`` of eq. 23."""
    lambda_mse: float = 0.0
    """Weight of eq. 22's state MSE (on the predictive mean; see docs for why not on one sample)."""
    lambda_action_reg: float = 1e-3
    """``λ_1`` of eq. 22: weight of the action-variance regulariser eq. 23."""
    lambda_nll: float = 1.0
    """``λ_2`` of eq. 22: weight of the Gaussian next-state NLL (eq. 24–25 with the log Σ term kept)."""
    lambda_action_nll: float = 0.1
    """Weight of the censored-Gaussian (Tobit) NLL of the recorded reversed action (0 = pure VAE)."""
    mc_samples: int = 16
    """Monte Carlo action samples per state for the predictive distribution in training."""
    init_noise_std: tuple[float, float, float, float, float] = (0.05, 0.05, 0.1, 0.1, 0.02)
    """Initial ``Σ^{1/2}`` per state dimension."""
    heteroscedastic: bool = True
    """Let the encoder scale ``Σ^{1/2}`` per state by ``exp(s(S))``, ``|s| <= noise_log_range``."""
    noise_log_range: float = 3.0
    """Bound on the log of the state-dependent noise scale."""

    def to_dict(self) -> dict:
        """JSON-able form."""
        return dataclasses.asdict(self)


def wrapped_error(pred: Tensor, true: Tensor) -> Tensor:
    """``true - pred`` per state dimension with the heading difference wrapped into ``[-π, π)``."""
    e = true - pred
    return torch.cat([e[..., :4], dyn.wrap_angle(e[..., 4:5])], -1)


class MotionPredictor(nn.Module):
    """The trained reverse model: ``p(a|S; φ)`` plus the stochastic bicycle model it was trained with.

    Attributes:
        params: the vehicle (bounds, wheelbase) of the decoder.
        dt: the time step [s] of one prediction.
        config: architecture and loss weights.
    """

    def __init__(self, params: VehicleParams, dt: float, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.params = params
        self.dt = float(dt)
        self.config = config or ModelConfig()
        c = self.config
        if c.activation not in ACTIVATIONS:
            raise ValueError(f"activation {c.activation!r} is not one of {sorted(ACTIVATIONS)}")
        dims = [FEATURE_DIM] + [c.hidden] * c.layers
        mods: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            mods += [nn.Linear(a, b), ACTIVATIONS[c.activation]()]
        mods.append(nn.Linear(dims[-1], 4 + (5 if c.heteroscedastic else 0)))
        self.encoder = nn.Sequential(*mods)
        self.log_noise_std = nn.Parameter(torch.log(torch.tensor(c.init_noise_std, dtype=torch.float32)))
        self.register_buffer(
            "half_range", torch.tensor([params.max_accel, params.max_steer], dtype=torch.float32)
        )
        self.register_buffer("std_scale", torch.ones(5))
        """Per-dimension factor on the predictive std, fitted on the validation split after training
        (σ-scaling, :func:`controllers.predictor.evaluate.variance_scale`); ones = uncalibrated."""

    # ------------------------------------------------------------------------------------------ encoder
    def features(self, states: Tensor, goals: Tensor) -> Tensor:
        """What the encoder sees, ``[B, 9]`` (see :func:`goal_features`)."""
        return goal_features(states, goals)

    def _heads(self, states: Tensor, goals: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Action mean, std ``[B, 2]`` (physical units), std as a fraction of the half-range, noise var ``[B, 5]``."""
        out = self._encode(states, goals)
        return (*self._action_heads(out), self._noise_var(out))

    def _encode(self, states: Tensor, goals: Tensor) -> Tensor:
        """The encoder's raw output ``[B, 4 (+5)]``; the heads below turn it into distributions."""
        return self.encoder(self.features(states, goals))

    def _action_heads(self, out: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Action mean, std (physical units) and std as a fraction of the half-range from the encoder output."""
        c = self.config
        mean = out[..., :2] * self.half_range
        frac = c.sigma_floor + (1.0 - 2 * c.reg_eps - c.sigma_floor) * torch.sigmoid(out[..., 2:4])
        return mean, frac * self.half_range, frac

    def _noise_var(self, out: Tensor) -> Tensor:
        """Per-state plant noise variance ``Σ(S)`` ``[B, 5]`` from the encoder output."""
        c = self.config
        log_std = self.log_noise_std.expand(*out.shape[:-1], 5)
        if c.heteroscedastic:
            r = c.noise_log_range
            log_std = log_std + r * torch.tanh(out[..., 4:9] / r)
        return torch.exp(2 * log_std)

    def action_distribution(self, states: Tensor, goals: Tensor) -> tuple[Tensor, Tensor]:
        """``p(a | S; φ)``: mean and std ``[B, 2]`` of ``[throttle, steer]`` for states ``[B, 5]``, goals ``[B, 3]``.

        Runs in ``torch.inference_mode`` (no autograd; the results cannot enter a graph) and skips the
        plant-noise heads. The decoder clips actions to the bounds, so the effective action law is this
        Gaussian censored at ``±(max_accel, max_steer)``.
        """
        with torch.inference_mode():
            mean, std, _ = self._action_heads(self._encode(states.float(), goals.float()))
        return mean, std

    @property
    def state_noise_std(self) -> Tensor:
        """Learned plant noise std ``Σ^{1/2}`` ``[5]`` ([m], [m], [m/s], [m/s], [rad]).

        With ``config.heteroscedastic`` this is the base level; :meth:`noise_std` gives the per-state value
        the predictive distribution uses.
        """
        return self.log_noise_std.detach().exp()

    def noise_std(self, states: Tensor, goals: Tensor) -> Tensor:
        """Per-state plant noise std ``[B, 5]`` (equals :attr:`state_noise_std` if not heteroscedastic)."""
        with torch.no_grad():
            return self._noise_var(self._encode(states.float(), goals.float())).sqrt()

    # ------------------------------------------------------------------------------------------ decoder
    def decode(self, states: Tensor, actions: Tensor, noise: bool = False, generator=None) -> Tensor:
        """Decoder: the bicycle model from ``states`` under ``actions`` (+ plant noise if ``noise``)."""
        eps = None
        if noise:
            eps = torch.randn(states.shape, generator=generator, device=states.device) * self.log_noise_std.exp()
        return dyn.step(states, actions, self.params, self.dt, eps)

    def predictive(
        self, states: Tensor, goals: Tensor, n_samples: int | None = None, generator=None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Next-state predictive distribution: mean ``[B, 5]``, std ``[B, 5]``, and one reparameterised sample.

        Monte Carlo: ``n_samples`` actions from ``p(a|S)`` through the bicycle model; variance = sample
        variance + ``Σ``; the std is then multiplied by :attr:`std_scale` (the validation calibration).
        Heading statistics are taken on the wrapped change of heading. Differentiable.
        """
        k = n_samples or self.config.mc_samples
        mean_a, std_a, _, noise_var = self._heads(states, goals)
        xi = torch.randn((k,) + mean_a.shape, generator=generator, device=states.device)
        z = mean_a + std_a * xi  # [K, B, 2]
        nxt = dyn.step(states.expand(k, *states.shape), z, self.params, self.dt)
        d = wrapped_error(states, nxt)  # change per sample, heading wrapped
        dm = d.mean(0)
        var = d.var(0, unbiased=True) + noise_var
        mean = states + dm
        mean = torch.cat([mean[..., :4], dyn.wrap_angle(mean[..., 4:5])], -1)
        return mean, var.sqrt() * self.std_scale, nxt[0]

    def forward(self, states: Tensor, goals: Tensor) -> tuple[Tensor, Tensor]:
        """Predictive next-state mean and std (the module's call form)."""
        mean, std, _ = self.predictive(states, goals)
        return mean, std

    # --------------------------------------------------------------------------------------------- loss
    def loss(
        self, states: Tensor, actions: Tensor, next_states: Tensor, goals: Tensor, generator=None
    ) -> tuple[Tensor, dict[str, float]]:
        """Eq. 22 as trained here: ``λ_mse MSE + λ_1 R_a + λ_2 NLL(S'') + λ_a Tobit(a')``; returns (loss, parts)."""
        c = self.config
        k = c.mc_samples
        mean_a, std_a, frac, noise_var = self._heads(states, goals)
        xi = torch.randn((k,) + mean_a.shape, generator=generator, device=states.device)
        z = mean_a + std_a * xi
        nxt = dyn.step(states.expand(k, *states.shape), z, self.params, self.dt)
        d = wrapped_error(states, nxt)
        dm = d.mean(0)
        var = d.var(0, unbiased=True) + noise_var
        err = wrapped_error(states + dm, next_states)
        nll = 0.5 * (torch.log(2 * math.pi * var) + err**2 / var)
        mse = (err**2).mean()
        r_a = -(torch.log(frac + c.reg_eps) + torch.log(1 - frac - c.reg_eps)).mean()
        lo, hi = -self.half_range, self.half_range
        tobit = censored_gaussian_nll(actions, mean_a, std_a, lo, hi).mean()
        total = c.lambda_nll * nll.mean() + c.lambda_mse * mse + c.lambda_action_reg * r_a
        if c.lambda_action_nll:
            total = total + c.lambda_action_nll * tobit
        parts = {
            "loss": total.item(),
            "nll": nll.mean().item(),
            "mse": mse.item(),
            "r_a": r_a.item(),
            "action_nll": tobit.item(),
        }
        return total, parts


def censored_gaussian_nll(a: Tensor, mean: Tensor, std: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """NLL of actions ``a`` under ``clip(N(mean, std²), lo, hi)`` (a Tobit model), per element.

    An action at a bound carries the probability mass beyond it; inside, the Gaussian density. This is
    the proper likelihood of clipped actions, where a plain Gaussian NLL is mis-specified.
    """
    tol = 1e-6 * (hi - lo)
    zlo = (lo - mean) / std
    zhi = (hi - mean) / std
    normal = torch.distributions.Normal(torch.zeros_like(mean), torch.ones_like(mean))
    at_lo = a <= lo + tol
    at_hi = a >= hi - tol
    inside = 0.5 * ((a - mean) / std) ** 2 + torch.log(std) + 0.5 * math.log(2 * math.pi)
    lo_mass = -torch.log(normal.cdf(zlo).clamp_min(1e-12))
    hi_mass = -torch.log((1 - normal.cdf(zhi)).clamp_min(1e-12))
    return torch.where(at_lo, lo_mass, torch.where(at_hi, hi_mass, inside))
