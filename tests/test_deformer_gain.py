"""benchmarks/deformer_gain.py: the gain and cosine it reports, on fields with known answers,
and the script end to end on a small simulated robot with the shipped checkpoint."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from .helpers import load_script
from .test_geometry_propagators import beam, bend, twist  # noqa: F401 (the 120 mm beam fixture and exact fields)

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "benchmarks" / "deformer_gain.py"


def _module():
    return load_script(SCRIPT)


def test_gain_and_cosine_of_known_fields():
    gains = _module().gains
    rng = np.random.default_rng(0)
    y = rng.normal(size=(20, 50, 3)) * np.linspace(0, 1, 20)[:, None, None]
    assert gains(2 * y, y)["gain"] == pytest.approx(2.0) and gains(2 * y, y)["cosine"] == pytest.approx(1.0)
    g = gains(-0.5 * y, y)
    assert g["gain"] == pytest.approx(-0.5) and g["cosine"] == pytest.approx(-1.0)
    only_w = y.copy()
    only_w[..., :2] = 0
    g = gains(only_w, y)
    assert g["gain_w"] == pytest.approx(1.0) and g["gain_u"] == 0 and g["gain_v"] == 0 and 0 < g["gain"] < 1
    assert g["frames"] == int((np.linspace(0, 1, 20) >= 0.3).sum())  # frames below 30 % of the largest are left out


def test_surface_curvatures_of_a_known_field():
    from tactoflow.geometry.cage import make_cage

    cage = make_cage((0, 0, 0), (0, 0, 1), (1, 0, 0), footprint_mm=(30, 30), margin=1.2, depth_mm=5, outward_mm=5,
                     resolution=15)
    L = cage.nodes_local
    field = np.zeros_like(L)
    k_u, k_v, twist = 0.02, -0.005, 0.008  # 1/mm
    field[:, 2] = 0.3 + 0.01 * L[:, 0] + 0.5 * k_u * L[:, 0] ** 2 + 0.5 * k_v * L[:, 1] ** 2 + twist * L[:, 0] * L[:, 1]
    field[:, 2] += 0.1 * L[:, 2] ** 2  # off the surface layer: must not enter the fit
    field[:, 1] = 0.4  # uniform in-plane motion along v
    c = _module().surface_curvatures(field, L)
    assert c["k_u"] == pytest.approx(k_u) and c["k_v"] == pytest.approx(k_v) and c["twist"] == pytest.approx(twist)
    assert c["rms_u"] == 0 and c["rms_v"] == pytest.approx(0.4)


def test_slab_rates_are_the_strain_the_continuation_propagator_carries(beam):
    """Cage nodes moved by an exact bend (curvature 1/60 mm) or twist (1 deg/mm): slab_rates reads
    back that bending rate with a zero twist rate, or that twist with a zero bending rate, and both
    zero at rest; body_slab_rates reads the same from the Gaussians' own motion, to 1 %."""
    from tactoflow.geometry.cage import make_cage
    from tactoflow.geometry.continuation import ContinuationPropagator

    cage = make_cage([0, 0, 0], [0, 0, 1], [1, 0, 0])
    prop = ContinuationPropagator().bind(beam, cage)
    fields = np.stack([np.zeros_like(cage.nodes), bend(cage.nodes) - cage.nodes, twist(cage.nodes) - cage.nodes])
    k, t = _module().slab_rates(prop, fields @ cage.rotation)  # cage-local displacements
    assert k[0] == pytest.approx(0.0, abs=1e-9) and t[0] == pytest.approx(0.0, abs=1e-9)
    assert abs(k[1]) == pytest.approx(1 / 60, rel=0.02) and abs(t[1]) < 1e-4
    assert abs(t[2]) == pytest.approx(np.radians(1.0), rel=0.02) and abs(k[2]) < 1e-4
    moved = np.stack([beam, bend(beam), twist(beam)]) - beam[None]
    kb, tb = _module().body_slab_rates(prop, moved)
    assert kb[0] == pytest.approx(0.0, abs=1e-9) and abs(kb[1]) == pytest.approx(1 / 60, rel=0.01)
    assert abs(tb[2]) == pytest.approx(np.radians(1.0), rel=0.01) and abs(tb[1]) < 1e-5 and abs(kb[2]) < 1e-5
    assert np.sign(kb[1]) == np.sign(k[1]) and np.sign(tb[2]) == np.sign(t[2])


def test_edge_ratios_of_a_known_map():
    i, j = np.mgrid[0:10, 0:10]
    frame = np.full((10, 10), -0.4)
    frame[(i < 2) | (i > 7)] = -0.2  # outer rows (v edges) at half the centre
    frame[(j < 2) | (j > 7)] *= 0.75  # outer columns (u edges) at three quarters, corners both
    centre, rows, cols = _module().edge_ratios(frame)
    assert centre == pytest.approx(-0.4) and rows == pytest.approx(0.5) and cols == pytest.approx(0.75)


def test_deformer_gain_script_on_a_simulated_robot(tmp_path):
    data = tmp_path / "pn.mcap"
    sim = subprocess.run([sys.executable, "-m", "tactoflow.cli", "sim", "pneunet-bend", "--out", str(data), "--points",
                          "1500", "--key-poses", "4", "--between", "2"], capture_output=True, text=True, cwd=tmp_path)
    assert sim.returncode == 0, sim.stderr
    proc = subprocess.run([sys.executable, str(SCRIPT), str(data), "--threads", "1"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    row = [ln for ln in proc.stdout.splitlines() if ln.startswith("| robot/pneunet/bend")]
    assert len(row) == 1, proc.stdout
    gain, cos = (float(c) for c in row[0].split("|")[4:6])
    assert 0.3 < gain < 1.5 and cos > 0.7, row  # the shipped GAT follows the PneuNet's bend (docs/training.md)
    proc = subprocess.run([sys.executable, str(SCRIPT), str(data), "--threads", "1", "--curvature"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    rows = [ln.split("|")[1:-1] for ln in proc.stdout.splitlines() if ln.startswith("| robot/pneunet/bend")]
    assert len(rows) == 7, proc.stdout
    k_u = [[float(x) for x in r[2].split("/")] for r in rows]  # label / prediction, 1e-3 / mm
    # the PneuNet bends along its body (u): the labels' curvature grows along the ramp, and so does the prediction's
    assert k_u[-1][0] > k_u[0][0] + 5 and k_u[-1][1] > k_u[0][1] + 5, rows
    proc = subprocess.run([sys.executable, str(SCRIPT), str(data), "--threads", "1", "--slab"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    rows = [ln.split("|")[1:-1] for ln in proc.stdout.splitlines() if ln.startswith("| robot/pneunet/bend")]
    assert len(rows) in (7, 8), proc.stdout  # the 7 spread frames and the body's peak, if not among them
    body, lab, pred = zip(*([float(x) for x in r[2].split("/")] for r in rows))  # bending rates, 1e-3 / mm
    # the body bends along the ramp; the labels' and the prediction's slabs turn the same way, by less on this
    # sparse, fast file (1500 points, 10 frames: labels ~0.3 of it, the filtered prediction ~0.5)
    assert body[0] == 0 and max(np.abs(body)) > 10, rows
    top = int(np.argmax(np.abs(body)))
    assert 0.1 < lab[top] / body[top] < 1.2 and 0.1 < pred[top] / body[top] < 2, rows
    assert float(rows[top][3].split(",")[0]) == pytest.approx(lab[top] / body[top], abs=0.02), rows
    proc = subprocess.run([sys.executable, str(SCRIPT), str(data), "--slab", "--curvature"], capture_output=True,
                          text=True)
    assert proc.returncode != 0 and "pass one of them" in proc.stderr, (proc.returncode, proc.stderr)
    proc = subprocess.run([sys.executable, str(SCRIPT), str(data), "--edges"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    rows = [ln.split("|")[1:-1] for ln in proc.stdout.splitlines() if ln.startswith("| robot/pneunet/bend")]
    assert len(rows) == 7, proc.stdout
    centre, outer_rows, outer_cols = (float(x) for x in rows[-1][2:5])
    # full bend: the map reads the concave bend, weaker at the patch's edges than at its centre
    assert centre < -0.05 and 0.3 < outer_rows < 1.0 and 0.3 < outer_cols < 1.0, rows
