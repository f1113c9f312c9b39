"""EMA smoothing and single-frame prediction: NaN frames are rejected, counted, and never
reach the state."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tactoflow.errors import TactoflowError
from tactoflow.learn.infer import EMA
from tactoflow.learn.models import MLPCageDeformer


def test_ema_formula_and_live_alpha():
    ema = EMA(0.25)
    np.testing.assert_allclose(ema.update(np.full(3, 4.0)), 4.0)  # first value initialises
    np.testing.assert_allclose(ema.update(np.zeros(3)), 3.0)  # 0.25 * 0 + 0.75 * 4
    ema.alpha = 1.0  # live change: pass-through
    np.testing.assert_allclose(ema.update(np.full(3, 7.0)), 7.0)


def test_ema_rejects_nan_and_keeps_state_finite():
    ema = EMA(0.5)
    assert ema.update(np.array([np.nan, 1.0])) is None and ema.rejected == 1
    ema.update(np.array([2.0, 2.0]))
    out = ema.update(torch.tensor([np.inf, 0.0]))
    assert ema.rejected == 2
    np.testing.assert_allclose(out, [2.0, 2.0])
    assert np.isfinite(ema.state).all()
    np.testing.assert_allclose(ema.update(np.array([0.0, 0.0])), [1.0, 1.0])


@pytest.mark.parametrize("alpha", [0.0, -0.1, 1.5, float("nan")], ids=["zero", "negative", "above-one", "nan"])
def test_ema_rejects_bad_alpha(alpha):
    with pytest.raises(TactoflowError, match="alpha"):
        EMA(alpha)
