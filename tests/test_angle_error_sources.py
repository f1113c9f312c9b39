"""benchmarks/angle_error_sources.py: the gain it reports, a run on a small simulated robot, and its
errors without data."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from .helpers import cli, load_script

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "benchmarks" / "angle_error_sources.py"


def test_rate_gain_reads_changes_from_the_first_frame():
    mod = load_script(SCRIPT)
    body = np.linspace(0.0, 1.0, 11) + 0.3
    assert abs(mod.rate_gain(0.5 * (body - 0.3) + 7.0, body) - 0.5) < 1e-12  # an offset is not a gain
    assert mod.rate_gain(np.zeros(3), np.zeros(3)) == 0.0


def test_on_a_simulated_twisting_robot_the_labels_with_the_bodys_rates_read_its_twist(tmp_path):
    out = tmp_path / "finger.mcap"
    proc = cli("sim", "finger-twist", "--points", "1500", "--key-poses", "3", "--between", "2", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    png = tmp_path / "figs" / "rates.png"
    proc = subprocess.run([sys.executable, str(SCRIPT), str(out), "--every", "2", "--threads", "1", "--figure", str(png)],
                          capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr
    row = next(ln for ln in proc.stdout.splitlines() if ln.startswith("| robot/fibre_tube/twist | rows |"))
    cells = [float(v) for v in row.strip("| ").split(" | ")[2:]]
    assert len(cells) == len(load_script(SCRIPT).VARIANTS) + 3  # + the readout's MAE, gain, other rate's MAE
    assert all(np.isfinite(cells)) and cells[-1] >= 0.0 and cells[-3] >= 0.0
    labels_cage, labels_body = cells[0], cells[1]
    assert labels_cage < 5.0 and labels_body < 5.0, row  # a perfect cage (and rate) follows the twist
    assert max(cells[2:7]) > labels_body  # the network and the readout do not
    assert "| rows | twist |" in proc.stdout  # the pooled table
    from matplotlib.image import imread

    img = imread(png)  # --figure: the body's and the readout's rate, one panel per sequence
    assert img.shape[1] > 200 and img.shape[0] > 150
    px = (img[..., :3].reshape(-1, 3) * 255).astype(int)
    orange = np.abs(px - [255, 127, 14]).sum(1) < 60  # matplotlib's tab:orange: the readout's curve is drawn
    assert orange.sum() > 50, orange.sum()


def test_without_the_data_it_says_which_command_makes_it(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPT), "--every", "0", str(tmp_path / "x.mcap")],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 1 and "--every 0: give a positive integer" in proc.stderr
    proc = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "x.mcap")], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "x.mcap: no such test sequence; simulate the test robots with `python docs/make_results.py" in proc.stderr
