"""EMA smoothing of cage displacements (the ``ema`` stage's state).

It rejects non-finite input and counts it, so a NaN frame never reaches the state (issue 6,
"Bad input"). One-frame prediction lives in the deformer stages
(:meth:`tactoflow.learn.stage.CheckpointDeformer.predict`).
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
