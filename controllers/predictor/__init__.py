"""Diffusion-based motion predictor (paper §III-B): forward sampler, time reversal, physics-informed VAE.

Public API::

    from controllers.predictor import MotionPredictor, load_predictor, DEFAULT_MODEL
    pred = load_predictor()                         # the shipped model; PredictorError on a bad file
    mean, std = pred.action_distribution(states, goals)   # p(a | S; φ), [B, 2] each
    pred.state_noise_std                            # learned Σ^{1/2}, [5]
    refine(pred, states, actions, next_states, goals, steps, lr)   # online VFE fine-tuning

See docs/predictor.md.
"""

from .checkpoint import DEFAULT_MODEL, load_predictor, save_checkpoint
from .errors import PredictorError
from .forward import Dataset, LotSpec, SamplerConfig, collect, load_dataset, save_dataset
from .model import ModelConfig, MotionPredictor, goal_features
from .resample import Resampled
from .reverse import Transitions, reverse_dataset, reverse_state, reversed_actions
from .train import TrainConfig, refine, train

__all__ = [
    "DEFAULT_MODEL",
    "Dataset",
    "LotSpec",
    "ModelConfig",
    "MotionPredictor",
    "PredictorError",
    "Resampled",
    "SamplerConfig",
    "TrainConfig",
    "Transitions",
    "collect",
    "goal_features",
    "load_dataset",
    "load_predictor",
    "refine",
    "reverse_dataset",
    "reverse_state",
    "reversed_actions",
    "save_checkpoint",
    "save_dataset",
    "train",
]
