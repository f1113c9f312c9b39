"""benchmarks/linear_probe.py: its ridge map on a known linear answer, and its error without data."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from .helpers import load_script

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "benchmarks" / "linear_probe.py"


def _module():
    return load_script(SCRIPT)


def test_ridge_recovers_a_linear_map_with_an_offset_from_several_sequences():
    rng = np.random.default_rng(0)
    a, c = rng.normal(size=(100, 12)), rng.normal(size=12)
    xs = [rng.normal(size=(300, 100)) for _ in range(3)]
    w = _module().ridge(xs, [x @ a + c for x in xs], rel=1e-9)
    assert w.shape == (101, 12)
    np.testing.assert_allclose(w[:100], a, atol=1e-6)
    np.testing.assert_allclose(w[100], c, atol=1e-6)
    # a heavy penalty shrinks the map towards zero: the gain such a fit reports falls below 1
    shrunk = _module().ridge(xs, [x @ a + c for x in xs], rel=10.0)
    assert np.linalg.norm(shrunk[:100]) < 0.5 * np.linalg.norm(a)


def test_without_the_beam_data_it_says_which_command_makes_it(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPT), "--data", str(tmp_path / "none")], capture_output=True,
                          text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "not found; run `tactoflow sim beam-train --points 5000" in proc.stderr


def test_scores_read_the_labels_the_bodys_own_nodes_and_the_rate_apart():
    rng = np.random.default_rng(1)
    t, c = 40, 6
    lab = np.hstack([rng.normal(size=(t, 3 * c)), np.linspace(0.1, 1.0, t)[:, None]])
    own = np.array([1, 4])
    pred = lab.copy()
    pred[:, -1] *= 0.9  # the rate read at 0.9
    field = pred[:, :-1].reshape(t, c, 3)
    field[:, own] *= 0.5  # the body's own nodes read at half
    field[:, [0, 2, 3, 5]] *= 2.0  # the others at double
    sc = _module().scores(pred, lab, own)
    assert abs(sc["gain_own"] - 0.5) < 1e-9 and abs(sc["gain_rate"] - 0.9) < 1e-9
    assert sc["gain"] > 1.0  # every node: dominated by the four read at double
    exact = _module().scores(lab, lab, own)
    assert all(abs(v - 1.0) < 1e-9 for v in exact.values())
