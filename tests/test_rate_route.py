"""benchmarks/rate_route.py: its noise-penalised ridge, its gain, and its errors without data."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from .helpers import load_script

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "benchmarks" / "rate_route.py"


def test_noise_ridge_is_least_squares_over_the_noise_it_stands_for():
    rng = np.random.default_rng(0)
    xs = [rng.normal(size=(200, 8)) * np.arange(1, 9) for _ in range(2)]
    ys = [x @ rng.normal(size=(8, 3)) + 0.5 for x in xs]
    mod = load_script(SCRIPT)
    w = mod.noise_ridge(xs, ys, 0.3, rel=0.0)
    # the same answer from many noisy copies of the inputs (what noise augmentation trains on)
    x, y = np.concatenate(xs), np.concatenate(ys)
    noisy = np.concatenate([x + rng.normal(size=x.shape) * 0.3 * x.std(0) for _ in range(400)])
    ref, *_ = np.linalg.lstsq(np.hstack([noisy, np.ones((len(noisy), 1))]), np.tile(y, (400, 1)), rcond=None)
    np.testing.assert_allclose(w, ref, atol=0.02)
    exact = mod.noise_ridge(xs, ys, 0.0, rel=0.0)
    assert np.abs(exact - ref).max() > 0.05  # without the noise term it is another fit: the term is what matches
    assert np.linalg.norm(w[:-1]) < np.linalg.norm(exact[:-1])


def test_gain_reads_a_share_over_the_frames_that_move():
    mod = load_script(SCRIPT)
    body = np.linspace(0.0, 1.0, 11)
    pred = 0.8 * body
    pred[:3] = 5.0  # frames under 30 % of the largest are not scored
    assert abs(mod.gain(pred, body) - 0.8) < 1e-12


def test_without_the_data_it_says_which_command_makes_it(tmp_path):
    run = lambda *a: subprocess.run([sys.executable, str(SCRIPT), *a], capture_output=True, text=True,  # noqa: E731
                                    cwd=ROOT, timeout=300)
    proc = run("--tests", str(tmp_path))
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "no test robots in" in proc.stderr and "docs/make_results.py --points 5000" in proc.stderr
    proc = run("--noise", "-1")
    assert proc.returncode == 1 and "--noise -1.0 is not valid" in proc.stderr
