"""``cosim predictor collect | train | evaluate`` (wired by :func:`add_predictor_commands`)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from cosim.core.errors import UserError

from .errors import PredictorError


def _bar(total: int, desc: str, unit: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True, leave=True)


def cmd_collect(args: argparse.Namespace) -> int:
    """Run the forward process and write a dataset file."""
    from .forward import SamplerConfig, collect, save_dataset

    kw = {}
    if args.episodes is not None:
        kw["episodes"] = args.episodes
    if args.sigma_max is not None:
        kw["sigma_max"] = (args.sigma_max, args.sigma_max)
    try:
        cfg = SamplerConfig(**kw)
    except ValueError as e:
        raise UserError(f"bad sampler config: {e}") from None
    t0 = time.perf_counter()
    with _bar(cfg.episodes, "collect", "episode") as bar:
        ds = collect(cfg, args.seed, progress=bar.update)
    sha = save_dataset(ds, args.out)
    dt = time.perf_counter() - t0
    print(
        f"{args.out}: {ds.n_transitions} transitions, {ds.n_drives} drives, {cfg.episodes} episodes, "
        f"seed {args.seed}, {dt:.1f} s, sha256 {sha[:12]}"
    )
    return 0


def plot_history(history: dict, path: str | Path) -> None:
    """Training/validation loss per epoch (the paper's Fig. 9) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    ep = history["epoch"]
    for ax, key, title in ((axes[0], "loss", "loss (eq. 22 as trained)"), (axes[1], "mse", "next-state MSE")):
        ax.plot(ep, [h.get(key, float("nan")) for h in history["train"]], label="train")
        ax.plot(ep, [h.get(key, float("nan")) for h in history["val"]], label="validation")
        ax.set_xlabel("epoch")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cmd_train(args: argparse.Namespace) -> int:
    """Train a predictor on a dataset and write the checkpoint plus its loss curves."""
    from .checkpoint import save_checkpoint
    from .forward import load_dataset
    from .model import ModelConfig
    from .train import TrainConfig, train

    ds = load_dataset(args.data)
    kw = {"seed": args.seed}
    if args.epochs is not None:
        kw["epochs"] = args.epochs
    cfg = TrainConfig(**kw)
    mcfg = ModelConfig()
    if args.hidden is not None:
        mcfg = ModelConfig(hidden=args.hidden)
    t0 = time.perf_counter()
    with _bar(cfg.epochs, "train", "epoch") as bar:

        def progress(epoch: int, n: int, parts: dict) -> None:
            bar.set_postfix(train=f"{parts['train']:.4f}", val=f"{parts['val']:.4f}")
            bar.update(1)

        pred, info = train(ds, mcfg, cfg, progress)
    info["train_seconds"] = time.perf_counter() - t0
    info["data_file"] = str(args.data)
    out = Path(args.out)
    save_checkpoint(pred, out, info)
    png = out.with_suffix(".loss.png")
    plot_history(info["history"], png)
    out.with_suffix(".history.json").write_text(json.dumps(info["history"], indent=1))
    h = info["history"]
    print(
        f"{out}: trained {cfg.epochs} epochs on {info['n_train']} transitions "
        f"({info['n_val']} validation) in {info['train_seconds']:.0f} s; loss "
        f"{h['train'][0]['loss']:.4f} -> {h['train'][-1]['loss']:.4f}; curves {png}"
    )
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Table II metrics of a model on a held-out dataset, to DIR/metrics.json."""
    from .checkpoint import DEFAULT_MODEL, load_predictor
    from .evaluate import evaluate
    from .forward import load_dataset
    from .reverse import reverse_dataset

    model_path = Path(args.model) if args.model else DEFAULT_MODEL
    pred = load_predictor(model_path)
    ds = load_dataset(args.data)
    info = getattr(pred, "info", {})
    if info.get("data_sha256") and info["data_sha256"] == ds.sha256:
        raise PredictorError(args.data, "this is the model's training dataset; evaluate on held-out seeds")
    if info.get("data_seed") is not None and int(info["data_seed"]) == ds.seed:
        raise PredictorError(
            args.data, f"collected with seed {ds.seed}, the seed of the model's training data; use another"
        )
    if ds.config.dt != pred.dt or ds.config.params != pred.params:
        raise PredictorError(args.data, "dataset dt/vehicle parameters differ from the model's")
    tr = reverse_dataset(ds)
    t0 = time.perf_counter()
    with _bar(1, "evaluate", "pass") as bar:
        m = evaluate(pred, tr, n_samples=args.samples, seed=args.seed)
        bar.update(1)
    m["seconds"] = time.perf_counter() - t0
    m["model"] = str(model_path)
    m["data"] = str(args.data)
    m["data_seed"] = ds.seed
    m["data_sha256"] = ds.sha256
    m["train_data_seed"] = info.get("data_seed")
    m["train_data_sha256"] = info.get("data_sha256")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(m, indent=1))
    c = [m[f"coverage_{k}sigma"]["overall"] * 100 for k in (1, 2, 3)]
    b = m["baseline_mse"]
    print(
        f"{out / 'metrics.json'}: n={m['n']} MSE {m['mse']:.4f} (persistence {b['persistence']:.4f}, "
        f"zero action {b['zero_action']:.4f}); coverage 1/2/3σ {c[0]:.2f} / {c[1]:.2f} / {c[2]:.2f} %"
    )
    return 0


def add_predictor_commands(subparsers) -> None:
    """Add ``collect``, ``train``, ``evaluate`` to an argparse subparsers object (each sets ``func``)."""
    p = subparsers.add_parser("collect", help="forward process: random drives out of parking spots")
    p.add_argument("--out", required=True, help="dataset file to write (.npz)")
    p.add_argument("--seed", type=int, required=True, help="seed of the whole collection")
    p.add_argument("--episodes", type=int, default=None, help="episodes (default: SamplerConfig.episodes)")
    p.add_argument("--sigma-max", type=float, default=None, help="σ_max as a fraction of each half-range")
    p.set_defaults(func=cmd_collect)

    p = subparsers.add_parser("train", help="train the physics-informed VAE on a dataset")
    p.add_argument("--data", required=True, help="dataset file from `collect`")
    p.add_argument("--out", required=True, help="checkpoint to write (.pt); curves go next to it")
    p.add_argument("--epochs", type=int, default=None, help="epochs (default: TrainConfig.epochs)")
    p.add_argument("--hidden", type=int, default=None, help="hidden width (default: ModelConfig.hidden)")
    p.add_argument("--seed", type=int, default=0, help="seed of split, weights and Monte Carlo draws")
    p.set_defaults(func=cmd_train)

    p = subparsers.add_parser("evaluate", help="Table II metrics on held-out drives → DIR/metrics.json")
    p.add_argument("--model", default=None, help="checkpoint (default: the shipped model)")
    p.add_argument("--data", required=True, help="held-out dataset (a seed not used in training)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--samples", type=int, default=256, help="Monte Carlo samples per state")
    p.add_argument("--seed", type=int, default=0, help="seed of the Monte Carlo draws")
    p.set_defaults(func=cmd_evaluate)


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point: ``python -m controllers.predictor.cli {collect,train,evaluate} ...``."""
    parser = argparse.ArgumentParser(prog="cosim predictor", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    add_predictor_commands(sub)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
