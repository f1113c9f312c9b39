"""Inference helpers for deformer stages: one-frame prediction and EMA smoothing.

Both reject non-finite input and count it, so a NaN frame never reaches the state
(issue 6, "Bad input").
"""

from __future__ import annotations

import numpy as np
import torch

from tactoflow.errors import TactoflowError


class EMA:
    """Exponential moving average s <- alpha * x + (1 - alpha) * s (paper, "Training Objective").

    alpha = 1 passes input through; smaller alpha smooths more. ``alpha`` may be changed live.
    A non-finite input is rejected: ``rejected`` counts it and the state is left unchanged.
    """

    def __init__(self, alpha: float) -> None:
        self.alpha = alpha
        self.state: np.ndarray | None = None
        self.rejected = 0

    @property
    def alpha(self) -> float:
        return self._alpha

    @alpha.setter
    def alpha(self, value: float) -> None:
        value = float(value)
        if not 0.0 < value <= 1.0:
            raise TactoflowError(f"EMA alpha={value} must be in (0, 1]; 1 disables smoothing")
        self._alpha = value

    def reset(self) -> None:
        self.state = None

    def update(self, x) -> np.ndarray | None:
        """Feed one value (e.g. cage displacements [C, 3] mm); returns the smoothed state,
        or None while nothing finite has arrived yet."""
        x = np.asarray(x.detach().cpu() if isinstance(x, torch.Tensor) else x, dtype=np.float32)
        if not np.isfinite(x).all():
            self.rejected += 1
            return None if self.state is None else self.state.copy()
        if self.state is None or self.state.shape != x.shape:
            self.state = x.copy()
        else:
            self.state = self._alpha * x + (1.0 - self._alpha) * self.state
        return self.state.copy()


class Predictor:
    """Runs a deformer on single frames in inference mode; rejects and counts NaN frames.

    ``predict(frame [H, W], t=None) -> [C, 3] (or [N, 3]) float32 mm``, or None for a
    rejected (non-finite) frame.
    """

    def __init__(self, model: torch.nn.Module, device: str | torch.device | None = None) -> None:
        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.rejected = 0

    def predict(self, frame, t: float | None = None) -> np.ndarray | None:
        x = torch.as_tensor(np.asarray(frame, dtype=np.float32))
        if x.shape != tuple(self.model.sensor_hw):
            raise TactoflowError(
                f"frame has shape {tuple(x.shape)}, the model expects {tuple(self.model.sensor_hw)}"
            )
        if not torch.isfinite(x).all():
            self.rejected += 1
            return None
        tt = None if t is None else torch.tensor([float(t)], device=self.device)
        with torch.inference_mode():
            out = self.model(x[None].to(self.device), tt)[0]
        return out.cpu().numpy()
