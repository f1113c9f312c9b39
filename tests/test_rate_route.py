"""benchmarks/rate_route.py: its noise-penalised ridge, its gain, and its errors without data."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from .helpers import load_script

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "benchmarks" / "rate_route.py"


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
