"""The paper's Table II on held-out drives: next-state MSE, 1/2/3σ coverage, and two baselines."""

from __future__ import annotations

import numpy as np
import torch

from cosim.core import dynamics as dyn

from .model import MotionPredictor, wrapped_error
from .reverse import Transitions

DIMS = ("x", "y", "vx", "vy", "h")
"""State dimension names, in order."""
IDEAL = {1: 0.6827, 2: 0.9545, 3: 0.9973}
"""Share of a Gaussian within ``k`` standard deviations of its mean."""
DEFINITION = (
    "coverage_{k}sigma[d] is the share of held-out reversed transitions whose true next-state component d "
    "lies within k predictive standard deviations of the predictive mean (|true - mean| <= k*std, heading "
    "difference wrapped to [-pi, pi)), where mean and std come from Monte Carlo samples of the action "
    "distribution pushed through the bicycle model plus the learned plant noise Sigma; 'overall' pools "
    "all (transition, dimension) pairs."
)
"""The one-sentence coverage definition written into ``metrics.json``."""


def _per_dim(v: np.ndarray) -> dict[str, float]:
    return {d: float(x) for d, x in zip(DIMS, v, strict=True)}


def _mse(pred: np.ndarray, true: np.ndarray) -> tuple[float, dict[str, float]]:
    e = wrapped_error(torch.as_tensor(pred), torch.as_tensor(true)).numpy()
    return float((e**2).mean()), _per_dim((e**2).mean(0))


def predict_all(
    pred: MotionPredictor, tr: Transitions, n_samples: int = 256, seed: int = 0, batch: int = 4096
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predictive mean, std and one reparameterised decoder sample ``[n, 5]`` for every transition."""
    gen = torch.Generator().manual_seed(seed)
    s = torch.as_tensor(tr.states, dtype=torch.float32)
    g = torch.as_tensor(tr.goals, dtype=torch.float32)
    means, stds, samples = [], [], []
    with torch.no_grad():
        for i in range(0, len(s), batch):
            m, sd, smp = pred.predictive(s[i : i + batch], g[i : i + batch], n_samples, gen)
            means.append(m.double())
            stds.append(sd.double())
            samples.append(smp.double())
    return torch.cat(means).numpy(), torch.cat(stds).numpy(), torch.cat(samples).numpy()


def residuals(pred: MotionPredictor, tr: Transitions, n_samples: int = 256, seed: int = 0
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``true - predictive mean`` (heading wrapped), the predictive std and one sample, each ``[n, 5]``."""
    mean, std, sample = predict_all(pred, tr, n_samples, seed)
    err = wrapped_error(torch.as_tensor(mean), torch.as_tensor(tr.next_states)).numpy()
    return err, std, sample


def coverage(err: np.ndarray, std: np.ndarray) -> dict[str, dict[str, float]]:
    """``coverage_{k}sigma`` for k = 1, 2, 3: per dimension and ``overall`` (pooled)."""
    out = {}
    for k in (1, 2, 3):
        inside = np.abs(err) <= k * std
        d = _per_dim(inside.mean(0))
        d["overall"] = float(inside.mean())
        out[f"coverage_{k}sigma"] = d
    return out


def variance_scale(err: np.ndarray, std: np.ndarray) -> np.ndarray:
    """σ-scaling: per dimension the factor ``c_d`` minimising the Gaussian NLL of ``err`` under ``N(0, (c_d std)²)``.

    ``c_d = sqrt(mean((err_d / std_d)²))`` over the transitions ``[n, 5]``; 1 where the predicted std was
    already right on average. Fitted on the validation split after training (``TrainConfig.calibrate``).
    """
    z2 = (np.asarray(err, dtype=float) / np.asarray(std, dtype=float)) ** 2
    return np.sqrt(z2.mean(0))


def evaluate(pred: MotionPredictor, tr: Transitions, n_samples: int = 256, seed: int = 0) -> dict:
    """Table II metrics for ``pred`` on ``tr`` (a dict ready for ``metrics.json``)."""
    if len(tr) == 0:
        raise ValueError("no transitions to evaluate")
    err, std, sample = residuals(pred, tr, n_samples, seed)
    true = tr.next_states
    mse, per_dim = float((err**2).mean()), _per_dim((err**2).mean(0))
    mse_sample, _ = _mse(sample, true)
    p, dt = pred.params, pred.dt
    base = {
        "persistence": _mse(dyn.step(tr.states, tr.prev_actions, p, dt), true)[0],
        "zero_action": _mse(dyn.step(tr.states, np.zeros_like(tr.actions), p, dt), true)[0],
    }
    true_action = _mse(dyn.step(tr.states, tr.actions, p, dt), true)[0]
    out = {
        "mse": mse,
        "per_dim_mse": per_dim,
        **coverage(err, std),
        "baseline_mse": base,
        "n": len(tr),
        "definition": DEFINITION,
        "mse_definition": (
            "mean over transitions and the 5 dimensions of (true next state - predictive mean)^2, units "
            "m^2, (m/s)^2, rad^2 mixed as in the paper, heading difference wrapped"
        ),
        "mse_reparam_sample": mse_sample,
        "mse_true_action": true_action,
        "improvement_vs_persistence": 1.0 - mse / base["persistence"] if base["persistence"] > 0 else None,
        "mean_predictive_std": _per_dim(std.mean(0)),
        "state_noise_std": _per_dim(pred.state_noise_std.double().numpy()),
        "std_scale": _per_dim(pred.std_scale.double().numpy()),
        "n_samples": n_samples,
        "ideal": {f"coverage_{k}sigma": v for k, v in IDEAL.items()},
    }
    return out
