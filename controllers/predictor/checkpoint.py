"""Checkpoint files: weights, model config, vehicle parameters, dt, and the training data's identity."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from cosim.core.dynamics import VehicleParams

from .errors import PredictorError
from .model import FEATURE_DIM, FEATURES, ModelConfig, MotionPredictor

CHECKPOINT_FORMAT = "cosim-predictor-checkpoint/1"
"""Format tag stored in every checkpoint; loading refuses other tags."""
DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "default.pt"
"""The shipped pretrained model (made by ``python -m controllers.predictor.make_default``)."""


def save_checkpoint(pred: MotionPredictor, path: str | Path, info: dict | None = None) -> None:
    """Write ``pred`` with its config and ``info`` (dataset hash, history...) to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": CHECKPOINT_FORMAT,
        "features": FEATURES,
        "feature_dim": FEATURE_DIM,
        "model_config": pred.config.to_dict(),
        "params": dataclasses.asdict(pred.params),
        "dt": pred.dt,
        "state_dict": {k: v.detach().clone() for k, v in pred.state_dict().items()},
        "info": info or {},
    }
    torch.save(blob, path)


def read_checkpoint(path: str | Path) -> dict:
    """The raw checkpoint dict; :class:`PredictorError` naming the file if missing or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise PredictorError(path, "checkpoint file not found")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch.load raises many types on junk (struct.error, UnpicklingError, ...)
        raise PredictorError(path, f"not a predictor checkpoint (corrupt or wrong format: {e})") from None
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        fmt = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise PredictorError(path, f"checkpoint format {fmt!r}, this code reads {CHECKPOINT_FORMAT!r}")
    return blob


def load_predictor(path: str | Path | None = None) -> MotionPredictor:
    """Load a :class:`MotionPredictor` (``None`` → :data:`DEFAULT_MODEL`), in eval mode.

    Raises :class:`PredictorError` naming the file if it is missing, corrupt, or was written for a
    different feature set, architecture or parameter set than this code knows.
    """
    path = DEFAULT_MODEL if path is None else Path(path)
    blob = read_checkpoint(path)
    if blob.get("features") != FEATURES or blob.get("feature_dim") != FEATURE_DIM:
        raise PredictorError(
            path,
            f"checkpoint features {blob.get('features')!r}/{blob.get('feature_dim')!r} do not match "
            f"this code's {FEATURES!r}/{FEATURE_DIM}; retrain with `cosim predictor train`",
        )
    try:
        mc = dict(blob["model_config"])
        mc["init_noise_std"] = tuple(mc["init_noise_std"])
        mc.setdefault("activation", "silu")  # checkpoints without ModelConfig.activation are SiLU
        config = ModelConfig(**mc)
        params = VehicleParams(**blob["params"])
        pred = MotionPredictor(params, float(blob["dt"]), config)
        state = dict(blob["state_dict"])
        state.setdefault("std_scale", torch.ones(5))  # checkpoints from before the calibration: uncalibrated
        pred.load_state_dict(state)
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise PredictorError(path, f"checkpoint config does not match this code: {e}") from None
    pred.info = blob.get("info", {})
    pred.eval()
    return pred
