"""The active-inference controller as a package; importing it registers ``aif``.

:mod:`~controllers.aif.controller` (the decision), :mod:`~controllers.aif.candidates` (candidate
generation and rollouts), :mod:`~controllers.aif.adapter` (the predictor, numpy in and out),
:mod:`~controllers.aif.behaviour` (approach, re-entry, unstick), :mod:`~controllers.aif.efe` and
:mod:`~controllers.aif.vfe` (the free energies).
"""

from controllers.aif.adapter import NumpyPredictor, PredictorUnavailable, default_predictor
from controllers.aif.config import AIFConfig
from controllers.aif.controller import AIFController
from controllers.registry import register
from controllers.warmup import warm_up
from cosim.core.dynamics import VehicleParams

__all__ = ["AIFConfig", "AIFController", "NumpyPredictor", "PredictorUnavailable", "default_predictor"]


def _precompile() -> None:
    warm_up(AIFController(0))


@register("aif", "active inference: predictor-sampled candidates, min expected free energy, VFE refinement",
          precompile=_precompile, config=AIFConfig)
def _make(seed: int, config: AIFConfig | None = None) -> AIFController:
    try:
        import torch

        torch.set_num_threads(1)  # one controller process per AV on a 2-core machine
    except ImportError:
        pass
    ctrl = AIFController(seed, config=config)
    warm_up(ctrl)
    ctrl.vfe.warm_up(VehicleParams(), 0.1)
    return ctrl
