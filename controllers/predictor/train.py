"""Training of the physics-informed VAE (Algorithm 1 lines 6–12) and its online refinement (the VFE monitor)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import Tensor

from .evaluate import residuals, variance_scale
from .forward import Dataset
from .model import ModelConfig, MotionPredictor
from .reverse import Transitions, reverse_dataset


@dataclass(frozen=True)
class TrainConfig:
    """Optimiser settings (stored in the checkpoint)."""

    epochs: int = 12
    """Passes over the training transitions."""
    batch_size: int = 1024
    """Transitions per gradient step."""
    lr: float = 3e-3
    """Adam learning rate at the start (cosine decay to 5 % of it)."""
    weight_decay: float = 0.0
    """Adam weight decay."""
    val_fraction: float = 0.1
    """Share of episodes held out for the validation curve (split by episode, never by transition)."""
    seed: int = 0
    """Seeds the split, the initial weights and the Monte Carlo draws."""
    threads: int = 2
    """torch intra-op threads (this machine has 2 cores)."""
    calibrate: bool = True
    """After training, fit the predictive std's per-dimension scale on the validation split
    (:func:`controllers.predictor.evaluate.variance_scale`, stored as ``MotionPredictor.std_scale``)."""

    def to_dict(self) -> dict:
        """JSON-able form."""
        return asdict(self)


def split_by_episode(tr: Transitions, val_fraction: float, seed: int) -> tuple[Transitions, Transitions]:
    """Train/validation split: whole episodes go to one side."""
    eps = np.unique(tr.episode)
    rng = np.random.default_rng(seed)
    n_val = int(round(val_fraction * len(eps)))
    if val_fraction > 0 and len(eps) > 1:
        n_val = min(max(n_val, 1), len(eps) - 1)
    val_eps = rng.choice(eps, size=n_val, replace=False) if n_val else np.array([], dtype=eps.dtype)
    is_val = np.isin(tr.episode, val_eps)
    return tr.subset(~is_val), tr.subset(is_val)


def to_tensors(tr: Transitions) -> dict[str, Tensor]:
    """float32 tensors of a transition set."""
    return {
        k: torch.as_tensor(getattr(tr, k), dtype=torch.float32)
        for k in ("states", "actions", "next_states", "goals", "prev_actions")
    }


def _mean_loss(pred: MotionPredictor, t: dict[str, Tensor], gen: torch.Generator, batch: int = 8192) -> dict:
    """Average loss parts over ``t`` without gradients."""
    n = len(t["states"])
    sums: dict[str, float] = {}
    with torch.no_grad():
        for i in range(0, n, batch):
            sl = slice(i, i + batch)
            _, parts = pred.loss(t["states"][sl], t["actions"][sl], t["next_states"][sl], t["goals"][sl], gen)
            w = min(batch, n - i)
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v * w
    return {k: v / max(n, 1) for k, v in sums.items()}


def train(
    ds: Dataset,
    model_config: ModelConfig | None = None,
    cfg: TrainConfig | None = None,
    progress: Callable[[int, int, dict], None] | None = None,
) -> tuple[MotionPredictor, dict]:
    """Train a predictor on the reversed drives of ``ds``; returns it and the history/split info.

    ``progress(epoch, n_epochs, parts)`` is called after each epoch.
    """
    cfg = cfg or TrainConfig()
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    tr_all = reverse_dataset(ds)
    tr, va = split_by_episode(tr_all, cfg.val_fraction, cfg.seed)
    t, v = to_tensors(tr), to_tensors(va)
    pred = MotionPredictor(ds.config.params, ds.config.dt, model_config)
    opt = torch.optim.Adam(pred.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n = len(tr)
    steps_per_epoch = max(1, math.ceil(n / cfg.batch_size))
    total = cfg.epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(s, total) / total))
    )
    history: dict[str, list] = {"epoch": [], "train": [], "val": []}
    pred.train()
    first = _mean_loss(pred, t, gen)
    history["epoch"].append(0)
    history["train"].append(first)
    history["val"].append(_mean_loss(pred, v, gen) if len(va) else {})
    for epoch in range(1, cfg.epochs + 1):
        perm = torch.as_tensor(rng.permutation(n))
        sums: dict[str, float] = {}
        for i in range(0, n, cfg.batch_size):
            idx = perm[i : i + cfg.batch_size]
            loss, parts = pred.loss(t["states"][idx], t["actions"][idx], t["next_states"][idx], t["goals"][idx], gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            for k, val in parts.items():
                sums[k] = sums.get(k, 0.0) + val * len(idx)
        train_parts = {k: val / n for k, val in sums.items()}
        val_parts = _mean_loss(pred, v, gen) if len(va) else {}
        history["epoch"].append(epoch)
        history["train"].append(train_parts)
        history["val"].append(val_parts)
        if progress is not None:
            progress(epoch, cfg.epochs, {"train": train_parts["loss"], "val": val_parts.get("loss", float("nan"))})
    pred.eval()
    if cfg.calibrate and len(va):
        err, std, _ = residuals(pred, va, seed=cfg.seed)
        pred.std_scale.copy_(torch.as_tensor(variance_scale(err, std), dtype=torch.float32))
    info = {
        "data_sha256": ds.sha256,
        "data_seed": ds.seed,
        "data_config": ds.config.to_dict(),
        "train_config": cfg.to_dict(),
        "n_train": len(tr),
        "n_val": len(va),
        "val_episodes": sorted(int(e) for e in np.unique(va.episode)),
        "history": history,
        "std_scale": pred.std_scale.tolist(),
    }
    return pred, info


def refine(
    pred: MotionPredictor,
    states: Tensor,
    actions: Tensor,
    next_states: Tensor,
    goals: Tensor,
    steps: int = 20,
    lr: float = 1e-3,
    seed: int = 0,
) -> tuple[float, float]:
    """Fine-tune ``pred`` in place on observed transitions (VFE refinement, eq. 28); returns loss before/after.

    ``states --actions--> next_states`` are transitions in the controller's own time direction (the
    reversed process), ``goals`` ``[B, 3]`` their goal poses. The loss is :meth:`MotionPredictor.loss`
    (its NLL term is the expected-log-likelihood part of the VFE; the prior term is left to the caller's
    choice of ``steps``/``lr``, i.e. early stopping near the pretrained ``φ``).
    """
    gen = torch.Generator().manual_seed(seed)
    tensors = [torch.as_tensor(a, dtype=torch.float32) for a in (states, actions, next_states, goals)]
    was_training = pred.training
    pred.train()
    opt = torch.optim.Adam(pred.parameters(), lr=lr)
    with torch.no_grad():
        before = float(pred.loss(*tensors, generator=torch.Generator().manual_seed(seed))[0])
    for _ in range(steps):
        loss, _ = pred.loss(*tensors, generator=gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = float(pred.loss(*tensors, generator=torch.Generator().manual_seed(seed))[0])
    pred.train(was_training)
    return before, after
