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
