"""Make the shipped model ``controllers/models/default.pt`` and its Table II numbers.

``python -m controllers.predictor.make_default [--work DIR]`` runs, in order::

    cosim predictor collect  --out DIR/train.npz --seed 1
    cosim predictor train    --data DIR/train.npz --out controllers/models/default.pt
    cosim predictor collect  --out DIR/heldout.npz --seed 1001 --episodes 1000
    cosim predictor evaluate --data DIR/heldout.npz --out DIR/eval
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from .checkpoint import DEFAULT_MODEL
from .cli import main as cli_main

TRAIN_SEED = 1
"""Seed of the training collection."""
HELDOUT_SEED = 1001
"""Seed of the held-out collection (never used in training)."""


def main(argv: list[str] | None = None) -> int:
    """Collect, train, write the default checkpoint, evaluate on held-out seeds."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="runs/predictor-default", help="where data and metrics go")
    ap.add_argument("--no-install", action="store_true", help="leave controllers/models/default.pt alone")
    args = ap.parse_args(argv)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    model = work / "default.pt"
    steps = [
        ["collect", "--out", str(work / "train.npz"), "--seed", str(TRAIN_SEED)],
        ["train", "--data", str(work / "train.npz"), "--out", str(model)],
        ["collect", "--out", str(work / "heldout.npz"), "--seed", str(HELDOUT_SEED), "--episodes", "1000"],
        ["evaluate", "--model", str(model), "--data", str(work / "heldout.npz"), "--out", str(work / "eval")],
    ]
    for s in steps:
        print("cosim predictor " + " ".join(s), flush=True)
        rc = cli_main(s)
        if rc:
            return rc
    if args.no_install:
        return 0
    DEFAULT_MODEL.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(model, DEFAULT_MODEL)
    shutil.copyfile(model.with_suffix(".loss.png"), DEFAULT_MODEL.with_suffix(".loss.png"))
    print(f"wrote {DEFAULT_MODEL} ({DEFAULT_MODEL.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
