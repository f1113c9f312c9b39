"""summarise() and the Table I Markdown shape."""

from __future__ import annotations

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.metrics import summarise, table_one_markdown


def test_summarise_is_mean_and_population_std():
    assert summarise([1.0, 3.0]) == (2.0, 1.0)
    v = np.random.default_rng(0).random(50)
    assert summarise(v) == pytest.approx((v.mean(), v.std(ddof=0)))


def test_table_one_has_the_paper_rows_and_pooled_average():
    results = {
        "bending": {"iou/centre": [0.7, 0.8], "iou/full": [0.6, 0.8], "ssim/full": [0.5, 0.7],
                    "chamfer_mm/centre": [2.0, 2.0], "chamfer_mm/full": [3.0, 4.0]},
        "twisting": {"iou/centre": [0.7], "iou/full": [0.4], "ssim/full": [0.6], "chamfer_mm/full": [5.0]},
    }
    md = table_one_markdown(results).splitlines()
    assert md[0] == "| Deformation | IoU ↑ | SSIM ↑ | Chamfer (mm) ↓ |"
    rows = [line.split("|")[1].strip() for line in md[2:]]
    assert rows == ["Bending (center)", "Bending (full)", "Twisting (center)", "Twisting (full)", "**Average (full)**"]
    assert md[2] == "| Bending (center) | 0.75 ± 0.05 | -- | 2.00 ± 0.00 |"
    assert md[3] == "| Bending (full) | 0.70 ± 0.10 | 0.600 ± 0.100 | 3.50 ± 0.50 |"
    m, s = summarise([0.6, 0.8, 0.4])
    assert md[-1] == f"| **Average (full)** | {m:.2f} ± {s:.2f} | 0.600 ± 0.082 | 4.00 ± 0.82 |"


def test_table_one_bad_input_is_user_error():
    with pytest.raises(TactoflowError, match="unknown keys"):
        table_one_markdown({"bending": {"iou": [0.5]}})
    with pytest.raises(TactoflowError, match="empty"):
        table_one_markdown({})
    with pytest.raises(TactoflowError, match="NaN"):
        summarise([1.0, float("nan")])
