"""SSIM of rendered versus ground-truth RGB images (paper, Results, Table I).

Wang, Bovik, Sheikh & Simoncelli 2004, "Image quality assessment: from error visibility
to structural similarity", eq. 13, with their constants: an 11 x 11 circular-symmetric
Gaussian window of sigma 1.5 (``scipy.ndimage.gaussian_filter``, truncate 3.5 -> radius 5),
K1 = 0.01, K2 = 0.03, population (not sample) statistics, C1 = (K1 L)^2, C2 = (K2 L)^2 with
L = data_range (1 for images in [0, 1]). The SSIM map is averaged over pixels at least 5
from the border (where the window fits) and, for colour images, over channels. This equals
``skimage.metrics.structural_similarity(gaussian_weights=True, sigma=1.5,
use_sample_covariance=False, data_range=1, channel_axis=-1)``.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
from scipy import ndimage

from tactoflow.errors import TactoflowError
from tactoflow.metrics._checks import positive

SIGMA = 1.5
TRUNCATE = 3.5
RADIUS = int(TRUNCATE * SIGMA + 0.5)  # 5 -> an 11 x 11 window
K1 = 0.01
K2 = 0.03


def _as_image(name: str, img: object) -> np.ndarray:
    a = np.asarray(img, dtype=np.float64)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3:
        raise TactoflowError(f"{name} has shape {a.shape}; expected (H, W) or (H, W, C) with channels last")
    if min(a.shape[:2]) < 2 * RADIUS + 1:
        raise TactoflowError(f"{name} is {a.shape[0]}x{a.shape[1]} px; SSIM needs at least 11x11 (one window)")
    if not np.all(np.isfinite(a)):
        raise TactoflowError(f"{name} contains NaN or inf; render into finite values in [0, data_range]")
    return a


def ssim_map(pred: np.ndarray, gt: np.ndarray, *, data_range: float = 1.0) -> np.ndarray:
    """[H, W] per-pixel SSIM (channel mean) of two [H, W] or [H, W, C] images."""
    x, y = _as_image("pred", pred), _as_image("gt", gt)
    if x.shape != y.shape:
        raise TactoflowError(f"pred image {x.shape} and gt image {y.shape} differ; render at the gt resolution")
    L = positive("data_range", data_range)
    c1, c2 = (K1 * L) ** 2, (K2 * L) ** 2

    def blur(a: np.ndarray) -> np.ndarray:  # per channel, window never crosses channels
        return ndimage.gaussian_filter(a, sigma=(SIGMA, SIGMA, 0.0), truncate=TRUNCATE, mode="reflect")

    ux, uy = blur(x), blur(y)
    vx = blur(x * x) - ux * ux
    vy = blur(y * y) - uy * uy
    vxy = blur(x * y) - ux * uy
    s = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))
    return s.mean(axis=2)


def ssim(
    pred: np.ndarray,
    gt: np.ndarray,
    *,
    data_range: float = 1.0,
    mask: Optional[np.ndarray] = None,
) -> float:
    """Mean SSIM of `pred` and `gt` ([H, W] or [H, W, C], values in [0, data_range]).

    With `mask` (bool [H, W], e.g. the pixels the sensor-covered region projects to) the
    map is averaged over masked pixels inside the 5-px border crop instead of all of them.
    """
    s = ssim_map(pred, gt, data_range=data_range)
    r = RADIUS
    valid = np.zeros(s.shape, dtype=bool)
    valid[r:-r, r:-r] = True
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != s.shape or m.dtype != np.bool_:
            raise TactoflowError(f"SSIM mask {m.shape}/{m.dtype} must be bool (H, W) = {s.shape}")
        valid &= m
        if not valid.any():
            raise TactoflowError("SSIM mask selects no pixel at least 5 px from the border; enlarge the region")
    return float(s[valid].mean(dtype=np.float64))
