"""SSIM (Wang et al. 2004) against scikit-image, the independent reference."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from skimage.metrics import structural_similarity

from tactoflow.errors import TactoflowError
from tactoflow.metrics import ssim


def _skimage(a, b, data_range=1.0):
    kw = dict(gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=data_range)
    return structural_similarity(a, b, channel_axis=-1 if a.ndim == 3 else None, **kw)


def _structured(h, w):
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    checker = ((np.floor(x * 8) + np.floor(y * 8)) % 2)
    grad = x * 0.7 + y * 0.3
    img = np.stack([checker, grad, 0.5 + 0.5 * np.sin(20 * x * y)], axis=-1)
    noisy = ndimage.gaussian_filter(img, (1.2, 1.2, 0)) * 0.9 + 0.05
    return img, np.clip(noisy, 0, 1)


def _random(h, w, c, seed):
    rng = np.random.default_rng(seed)
    a = rng.random((h, w, c) if c else (h, w))
    return a, np.clip(a + 0.15 * rng.normal(size=a.shape), 0, 1)


@pytest.mark.parametrize(
    "a, b",
    [
        _random(32, 48, 3, 0),
        _random(11, 11, 3, 1),
        _random(64, 40, 0, 2),
        _structured(96, 128),
        _random(20, 30, 1, 3),
    ],
    ids=["random-rgb", "one-window", "random-gray", "structured-rgb", "single-channel"],
)
def test_ssim_matches_skimage(a, b):
    assert ssim(a, b) == pytest.approx(_skimage(a, b), abs=1e-4)
    assert abs(ssim(a, b) - _skimage(a, b)) < 1e-10


def test_ssim_data_range_and_identity():
    a, b = _structured(40, 40)
    assert ssim(a * 255, b * 255, data_range=255) == pytest.approx(_skimage(a * 255, b * 255, 255), abs=1e-10)
    assert ssim(a, a) == pytest.approx(1.0, abs=1e-12)
    assert ssim(a, 1 - a) < 0.5


def test_ssim_mask_averages_only_masked_pixels():
    a, b = _random(40, 40, 3, 5)
    full = np.ones((40, 40), bool)
    assert ssim(a, b, mask=full) == pytest.approx(ssim(a, b), abs=1e-12)
    left = np.zeros((40, 40), bool)
    left[:, :20] = True
    b2 = b.copy()
    b2[:, 25:] = a[:, 25:]  # right part perfect; the left mask does not see it
    assert ssim(a, b2, mask=left) == pytest.approx(ssim(a, b, mask=left), abs=1e-12)


def test_ssim_bad_input_is_user_error():
    with pytest.raises(TactoflowError, match="differ"):
        ssim(np.zeros((20, 20, 3)), np.zeros((20, 21, 3)))
    with pytest.raises(TactoflowError, match="11x11"):
        ssim(np.zeros((10, 20)), np.zeros((10, 20)))
    with pytest.raises(TactoflowError, match="channels last"):
        ssim(np.zeros((2, 20, 20, 3)), np.zeros((2, 20, 20, 3)))
    with pytest.raises(TactoflowError, match="no pixel"):
        ssim(np.zeros((20, 20)), np.zeros((20, 20)), mask=np.zeros((20, 20), bool))
