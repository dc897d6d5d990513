"""The predictor seen by the AIF controller: numpy in, numpy out (:class:`NumpyPredictor`), and the shipped one.

:func:`default_predictor` loads ``controllers/models/default.pt`` and raises when it cannot: the paper's
method is never swapped for another quietly.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

MODEL_FILE = Path(__file__).resolve().parents[1] / "models" / "default.pt"
"""The shipped predictor's file (``controllers.predictor.DEFAULT_MODEL``), named here without importing torch."""


class PredictorUnavailable(RuntimeError):
    """The AIF controller's predictor does not import or load; the message names the model file and why."""


def default_predictor() -> Any:
    """The shipped predictor (``controllers.predictor.DEFAULT_MODEL``, :data:`MODEL_FILE`).

    Raises :class:`PredictorUnavailable` naming the file when ``controllers.predictor`` (torch) does not
    import, and the predictor's own ``PredictorError`` (file and what is wrong) when the file does not load.
    """
    try:
        from controllers.predictor import load_predictor
    except ImportError as e:
        raise PredictorUnavailable(f"{MODEL_FILE}: the AIF controller's predictor does not import "
                                   f"(controllers.predictor: {e})") from e
    return load_predictor(None)


class NumpyPredictor:
    """Adapts a predictor (numpy fake or torch ``MotionPredictor``) to numpy in, numpy out.

    For a ``MotionPredictor`` with the ``goal-frame/1`` features and an MLP encoder, :meth:`heads` computes
    the features in numpy and runs only the encoder's matmuls in torch, from copies of its weights
    (:meth:`sync` copies them again after a refinement): at a batch of a hundred states the module's own
    call is mostly torch's per-operation overhead. The matmuls stay in torch because its thread count is
    set (one per controller process) and numpy's OpenBLAS threads cannot be limited without another
    dependency. ``tests/test_aif_run.py`` checks that both agree.
    """

    def __init__(self, pred: Any) -> None:
        self.pred = pred
        self._torch = hasattr(pred, "parameters")  # a torch.nn.Module takes and returns tensors
        self._layers: list[tuple[Any, Any]] | None = None
        if self._torch:
            self.sync()

    def sync(self) -> None:
        """Copy the torch module's weights into the numpy fast path (or disable it if it does not fit)."""
        self._layers = None
        self._bufs: dict[int, tuple[Any, np.ndarray, list[Any], np.ndarray]] = {}
        try:
            import torch
            from torch import nn

            from controllers.predictor.model import FEATURES, POS_SCALE, SPEED_SCALE
        except ImportError:
            return
        mods = list(getattr(self.pred, "encoder", []))
        lin = [m for m in mods if isinstance(m, nn.Linear)]
        acts = {type(m) for m in mods[1::2]}
        # in place, on the layer's own output tensor (NumpyPredictor._buffers)
        fns = {nn.SiLU: functools.partial(nn.functional.silu, inplace=True), nn.ReLU: torch.relu_}
        if (FEATURES != "goal-frame/1" or not lin or len(mods) != 2 * len(lin) - 1
                or len(acts) > 1 or not acts <= fns.keys()):
            return
        self._act = fns[acts.pop()] if acts else None
        self._scales = (float(POS_SCALE), float(SPEED_SCALE))
        self._layers = [(m.weight.detach().T.contiguous().float(), m.bias.detach().float()) for m in lin]
        c = self.pred.config
        self._half = self.pred.half_range.detach().numpy().astype(np.float64)
        self._frac = (float(c.sigma_floor), float(1.0 - 2 * c.reg_eps - c.sigma_floor))
        self._hetero = float(c.noise_log_range) if c.heteroscedastic else 0.0
        self._log_noise = self.pred.log_noise_std.detach().numpy().astype(np.float64)

    def _buffers(self, n: int) -> tuple[Any, np.ndarray, list[Any], np.ndarray]:
        """The tensors of one batch size ``n``, allocated once: features, each layer's output, numpy views.

        :meth:`heads` copies its results out of them; :meth:`sync` drops them.
        """
        bufs = self._bufs.get(n)
        if bufs is None:
            import torch

            if len(self._bufs) >= 8:
                self._bufs.clear()
            feat = torch.empty((n, 9), dtype=torch.float32)
            outs = [torch.empty((n, w.shape[1]), dtype=torch.float32) for w, _ in self._layers]
            bufs = self._bufs[n] = (feat, feat.numpy(), outs, outs[-1].numpy())
        return bufs

    def heads(self, states: np.ndarray, goals: np.ndarray,
              noise: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Action mean and std ``[B, 2]`` and the per-state plant noise std Σ^½(S) ``[B, 5]`` (or ``None``)."""
        states = np.asarray(states, dtype=float)
        goals = np.asarray(goals, dtype=float)
        if self._layers is not None:
            import torch

            # the matmuls in torch: its thread count is set, OpenBLAS's is not. No autograd to switch off:
            # the weights are detached copies and the features come from numpy
            t, feat, outs, out = self._buffers(len(states))
            _goal_frame_features(np.ascontiguousarray(states), np.ascontiguousarray(goals), *self._scales, feat)
            for (w, b), o in zip(self._layers, outs, strict=True):
                torch.addmm(b, t, w, out=o)
                if o is not outs[-1]:
                    self._act(o)
                t = o
            mean, std = np.empty((len(out), 2)), np.empty((len(out), 2))
            _action_heads(out, self._half, *self._frac, mean, std)
            if not noise:
                return mean, std, None
            h = out[:, 4:9].astype(float)
            log_n = self._log_noise + (self._hetero * np.tanh(h / self._hetero) if self._hetero else 0.0)
            return mean, std, np.exp(log_n)
        m, s = self.action_distribution(states, goals)
        if not noise:
            return m, s, None
        if self._torch:
            import torch

            n = self.pred.noise_std(torch.as_tensor(states, dtype=torch.float32),
                                    torch.as_tensor(goals, dtype=torch.float32)).numpy().astype(float)
        elif hasattr(self.pred, "noise_std"):
            n = np.asarray(self.pred.noise_std(states, goals), dtype=float)
        else:
            n = np.broadcast_to(self.state_noise_std, (len(states), 5))
        return m, s, n

    def action_distribution(self, states: np.ndarray, goals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std ``[B, 2]``."""
        if not self._torch:
            m, s = self.pred.action_distribution(states, goals)
            return np.asarray(m, dtype=float), np.asarray(s, dtype=float)
        import torch

        m, s = self.pred.action_distribution(torch.as_tensor(np.array(states), dtype=torch.float32),
                                             torch.as_tensor(np.array(goals), dtype=torch.float32))
        return m.numpy().astype(float), s.numpy().astype(float)

    @property
    def state_noise_std(self) -> np.ndarray:
        """Σ^½ ``[5]`` (the base level of a heteroscedastic model)."""
        s = self.pred.state_noise_std
        return np.asarray(s.numpy() if hasattr(s, "numpy") else s, dtype=float)

    def refine(self, states: np.ndarray, actions: np.ndarray, nxt: np.ndarray, goals: np.ndarray,
               steps: int = 1) -> Any:
        """The predictor's own fine-tune on observed transitions (when it has one); re-syncs the fast path."""
        from controllers.predictor.train import refine

        out = refine(self.pred, states, actions, nxt, goals, steps=steps)
        if self._torch:
            self.sync()
        return out


@njit(cache=True)
def _action_heads(h, half, lo, span, mean, std):  # pragma: no cover
    """The action heads from the encoder's output ``h`` ``[B, ≥4]`` (float32), compiled.

    ``mean = h[:, :2] · half`` and ``std = (lo + span · sigmoid(h[:, 2:4])) · half``, in float64 after an
    exact widening, in the numpy expression's operations and order (``tests/test_compiled.py``).
    """
    for b in range(h.shape[0]):
        for j in range(2):
            mean[b, j] = np.float64(h[b, j]) * half[j]
            std[b, j] = (lo + span / (1.0 + math.exp(-np.float64(h[b, 2 + j])))) * half[j]


@njit(cache=True)
def _goal_frame_features(s, g, pos, spd, out):  # pragma: no cover
    """The ``goal-frame/1`` features of states ``s`` ``[B, 5]`` toward goals ``g`` ``[B, 3]``, compiled.

    Written into ``out`` ``[B, 9]`` (float32): the predictor's features (``controllers.predictor.model``),
    computed in float64 in the numpy version's operations and order and rounded once, as its ``astype``.
    """
    for b in range(s.shape[0]):
        dx, dy = s[b, 0] - g[b, 0], s[b, 1] - g[b, 1]
        cg, sg = math.cos(g[b, 2]), math.sin(g[b, 2])
        ch, sh = math.cos(s[b, 4]), math.sin(s[b, 4])
        rel = s[b, 4] - g[b, 2]
        dist = math.sqrt(dx * dx + dy * dy + 1e-12)
        bx, by = -(ch * dx + sh * dy), -(-sh * dx + ch * dy)
        far = dist > 1e-6
        safe = dist if far else 1.0
        out[b, 0] = (cg * dx + sg * dy) / pos
        out[b, 1] = (-sg * dx + cg * dy) / pos
        out[b, 2] = math.cos(rel)
        out[b, 3] = math.sin(rel)
        out[b, 4] = (s[b, 2] * ch + s[b, 3] * sh) / spd
        out[b, 5] = (-s[b, 2] * sh + s[b, 3] * ch) / spd
        out[b, 6] = bx / safe if far else 1.0
        out[b, 7] = by / safe if far else 0.0
        out[b, 8] = dist / pos
