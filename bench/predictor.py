"""Predictor benchmarks: forward-sampler throughput, batched inference latency, training time.

    python bench/predictor.py [--model PATH] [--train]
    python bench/predictor.py --ablation     # inference cost per encoder width / activation / path

``--train`` also times `make_default`-equivalent training (collect + train + evaluate) in a temp dir.
Prints one JSON object (commands and results go to docs/performance.md).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from controllers.predictor import ModelConfig, MotionPredictor, SamplerConfig, collect, load_predictor
from controllers.predictor.model import goal_features
from cosim.core.dynamics import VehicleParams


def bench_sampler(episodes: int, seed: int = 0) -> dict:
    t = time.perf_counter()
    ds = collect(SamplerConfig(episodes=episodes), seed)
    dt = time.perf_counter() - t
    return {"episodes": episodes, "transitions": ds.n_transitions, "seconds": dt,
            "transitions_per_s": ds.n_transitions / dt}


def _inputs(batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``batch`` random candidate states around one goal in a lot."""
    rng = np.random.default_rng(0)
    s = torch.tensor(np.c_[rng.uniform(0, 20, (batch, 2)), rng.normal(0, 2, (batch, 2)),
                           rng.uniform(-3, 3, batch)], dtype=torch.float32)
    g = torch.tensor([[10.0, 2.75, -1.57]]).expand(batch, 3).contiguous()
    return s, g


def _timed(f, reps: int) -> dict:
    """Median and p90 wall time [ms] of ``f()`` after 30 warm-up calls."""
    for _ in range(30):
        f()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return {"median_ms": 1e3 * float(np.median(times)), "p90_ms": 1e3 * float(np.percentile(times, 90))}


def bench_inference(model: str | None, batch: int = 1024, reps: int = 300) -> dict:
    torch.set_num_threads(1)
    pred = load_predictor(model)
    s, g = _inputs(batch)
    out = {}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        out[f"threads_{threads}"] = _timed(lambda: pred.action_distribution(s, g), reps)
    torch.set_num_threads(1)
    return {"batch": batch, "hidden": pred.config.hidden, "activation": pred.config.activation, **out}


def bench_ablation(batch: int = 1024, reps: int = 300) -> dict:
    """What width, activation and the inference path each cost, 1 thread, untrained encoders (same FLOPs).

    ``action_distribution`` is the controller's path (action heads only, inference mode);
    ``all_heads_no_grad`` evaluates every head, including the plant-noise one, under ``no_grad``.
    """
    torch.set_num_threads(1)
    s, g = _inputs(batch)
    out = {}
    for activation in ("silu", "relu"):
        for hidden in (128, 96, 64, 48):
            pred = MotionPredictor(VehicleParams(), 0.1, ModelConfig(hidden=hidden, activation=activation)).eval()

            def now(pred=pred):
                pred.action_distribution(s, g)

            def before(pred=pred):
                with torch.no_grad():
                    pred._heads(s, g)

            out[f"{activation}_{hidden}"] = {"action_distribution_median_ms": _timed(now, reps)["median_ms"],
                                             "all_heads_no_grad_median_ms": _timed(before, reps)["median_ms"]}
    with torch.no_grad():
        out["features_median_ms"] = _timed(lambda: goal_features(s, g), reps)["median_ms"]
    return {"batch": batch, **out}


def analysis(seed: int = 1, episodes: int = 1000) -> dict:
    """Reversal replay error (noise-free) at two dt, and the persistence analysis quoted in docs/predictor.md."""
    from controllers.predictor import reverse_dataset
    from cosim.core import dynamics as dyn

    out = {}
    for dt in (0.1, 0.05):
        cfg = SamplerConfig(episodes=200, dt=dt, state_noise_std=(0.0,) * 5)
        tr = reverse_dataset(collect(cfg, seed))
        rep = dyn.step(tr.states, tr.actions, cfg.params, dt)
        err = rep - tr.next_states
        err[:, 4] = dyn.wrap_angle(err[:, 4])
        pos = np.hypot(err[:, 0], err[:, 1])
        out[f"reversal_dt_{dt}"] = {"pos_rms_m": float(np.sqrt((pos**2).mean())), "pos_max_m": float(pos.max()),
                                    "heading_exact_share": float((np.abs(err[:, 4]) < 1e-9).mean()),
                                    "speed_max_err": float(np.abs(dyn.speed(rep) - dyn.speed(tr.next_states)).max())}
    cfg = SamplerConfig(episodes=episodes)
    tr = reverse_dataset(collect(cfg, seed))

    def mse(a):
        e = dyn.step(tr.states, a, cfg.params, cfg.dt) - tr.next_states
        e[:, 4] = dyn.wrap_angle(e[:, 4])
        return float((e**2).mean())

    est = np.zeros_like(tr.actions)
    for d in range(2):
        x, y = tr.prev_actions[:, d], tr.actions[:, d]
        bins = np.quantile(x, np.linspace(0, 1, 41))
        b = np.clip(np.searchsorted(bins, x) - 1, 0, 39)
        for i in range(40):
            m = b == i
            if m.any():
                est[m, d] = y[m].mean()
    out["persistence_analysis"] = {"episodes": episodes, "seed": seed, "n": len(tr),
                                   "mse_persistence": mse(tr.prev_actions),
                                   "mse_binned_E_a_given_prev_a": mse(est),
                                   "mse_zero_action": mse(np.zeros_like(tr.actions)),
                                   "mse_true_action": mse(tr.actions)}
    return out


def bench_train() -> dict:
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        env = dict(os.environ)
        subprocess.run([sys.executable, "-m", "controllers.predictor.make_default", "--work", d, "--no-install"],
                       check=True, env=env)
        dt = time.perf_counter() - t
        m = json.loads((Path(d) / "eval" / "metrics.json").read_text())
    return {"seconds_collect_train_evaluate": dt, "mse": m["mse"],
            "coverage": {k: m[f"coverage_{k}sigma"]["overall"] for k in (1, 2, 3)}}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=None)
    ap.add_argument("--train", action="store_true")
    ap.add_argument("--analysis", action="store_true", help="reversal error and persistence analysis only")
    ap.add_argument("--ablation", action="store_true", help="inference cost per encoder width/activation only")
    args = ap.parse_args()
    if args.analysis:
        print(json.dumps(analysis(), indent=1))
        return 0
    if args.ablation:
        print(json.dumps({"ablation": bench_ablation(), "torch": torch.__version__}, indent=1))
        return 0
    res = {"sampler": bench_sampler(3000), "inference": bench_inference(args.model),
           "cpu_count": os.cpu_count(), "torch": torch.__version__}
    if args.train:
        res["train"] = bench_train()
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
