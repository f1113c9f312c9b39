"""Chamfer distance (mm) against a brute-force torch.cdist reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tactoflow.errors import TactoflowError
from tactoflow.metrics import (
    BallRegion,
    chamfer_directions,
    chamfer_distance,
    chamfer_distance_pytorch3d,
    region_mask,
)


def _reference(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    d = torch.cdist(torch.from_numpy(a), torch.from_numpy(b))  # [N, M], float64
    ab, ba = d.min(dim=1).values, d.min(dim=0).values
    ours = 0.5 * (ab.mean() + ba.mean())
    p3d = (ab**2).mean() + (ba**2).mean()
    return float(ours), float(p3d)


@pytest.mark.parametrize("n, m, seed", [(1, 1, 0), (37, 51, 1), (400, 300, 2)], ids=["one", "small", "medium"])
def test_chamfer_matches_brute_force(n, m, seed):
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=(n, 3)) * 10, rng.normal(size=(m, 3)) * 10 + 1.0
    ours, p3d = _reference(a, b)
    assert chamfer_distance(a, b) == pytest.approx(ours, rel=1e-12)
    assert chamfer_distance_pytorch3d(a, b) == pytest.approx(p3d, rel=1e-12)
    assert chamfer_distance(b, a) == pytest.approx(chamfer_distance(a, b), rel=1e-12)


def test_chamfer_closed_form_translation_and_asymmetry():
    a = np.zeros((1, 3))
    b = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 1.0]])
    # a->b: 1; b->a: (5 + 1) / 2 = 3; average 2; pytorch3d: 1 + (25 + 1) / 2 = 14
    assert chamfer_directions(a, b) == (1.0, 3.0)
    assert chamfer_distance(a, b) == 2.0
    assert chamfer_distance_pytorch3d(a, b) == 14.0
    assert chamfer_distance(b, b) == 0.0


def test_chamfer_masks_select_the_centre_region():
    rng = np.random.default_rng(4)
    canon = rng.uniform(-50, 50, (2000, 3))
    pred = canon.copy()
    far = np.linalg.norm(canon, axis=1) > 20
    pred[far] += 5.0  # only outside the centre region is wrong
    mask = region_mask(canon, BallRegion((0, 0, 0), 20))
    assert chamfer_distance(pred, canon, pred_mask=mask, gt_mask=mask) == 0.0
    assert chamfer_distance(pred, canon) > 0.5


def test_chamfer_bad_input_is_user_error():
    with pytest.raises(TactoflowError, match=r"\(N, 3\)"):
        chamfer_distance(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(TactoflowError, match="empty"):
        chamfer_distance(np.zeros((0, 3)), np.zeros((3, 3)))
    with pytest.raises(TactoflowError, match="NaN"):
        chamfer_distance(np.full((1, 3), np.nan), np.zeros((3, 3)))
    with pytest.raises(TactoflowError, match="pred_mask"):
        chamfer_distance(np.zeros((3, 3)), np.zeros((3, 3)), pred_mask=np.ones(2, bool))
    with pytest.raises(TactoflowError, match="empty"):
        chamfer_distance(np.zeros((3, 3)), np.zeros((3, 3)), gt_mask=np.zeros(3, bool))
