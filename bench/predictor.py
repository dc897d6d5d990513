"""Predictor benchmarks: forward-sampler throughput, batched inference latency, training time.

    python bench/predictor.py [--model PATH] [--train]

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

from controllers.predictor import SamplerConfig, collect, load_predictor


def bench_sampler(episodes: int, seed: int = 0) -> dict:
    t = time.perf_counter()
    ds = collect(SamplerConfig(episodes=episodes), seed)
    dt = time.perf_counter() - t
    return {"episodes": episodes, "transitions": ds.n_transitions, "seconds": dt,
            "transitions_per_s": ds.n_transitions / dt}


def bench_inference(model: str | None, batch: int = 1024, reps: int = 300) -> dict:
    torch.set_num_threads(1)
    pred = load_predictor(model)
    rng = np.random.default_rng(0)
    s = torch.tensor(np.c_[rng.uniform(0, 20, (batch, 2)), rng.normal(0, 2, (batch, 2)),
                           rng.uniform(-3, 3, batch)], dtype=torch.float32)
    g = torch.tensor([[10.0, 2.75, -1.57]]).expand(batch, 3).contiguous()
    out = {}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for _ in range(30):
            pred.action_distribution(s, g)
        times = []
        for _ in range(reps):
            t = time.perf_counter()
            pred.action_distribution(s, g)
            times.append(time.perf_counter() - t)
        out[f"threads_{threads}"] = {"median_ms": 1e3 * float(np.median(times)),
                                     "p90_ms": 1e3 * float(np.percentile(times, 90))}
    return {"batch": batch, **out}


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
    args = ap.parse_args()
    res = {"sampler": bench_sampler(3000), "inference": bench_inference(args.model),
           "cpu_count": os.cpu_count(), "torch": torch.__version__}
    if args.train:
        res["train"] = bench_train()
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
