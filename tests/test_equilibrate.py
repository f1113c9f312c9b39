"""Equilibration: `tactoflow sim flat-press`, `tactoflow equilibrate` and the calibrate stage's
sensitivity_file (docs/sensor_path.md, "Equilibration")."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.messages import RawFrame
from tactoflow.recording import read_messages
from tactoflow.sim.sensor import SensorModel
from tactoflow.stages.filters import adc_to_resistance, load_sensitivity
from tactoflow.testing import run_stage

from .helpers import cli

pytestmark = pytest.mark.timeout(120)


def _main(*args: str) -> int:
    from tactoflow.cli import main

    return main(list(args))


@pytest.fixture(scope="module")
def presses(tmp_path_factory):
    """Press recordings of two simulated patches (seeds 0 and 1), the first equilibrated as the reference."""
    d = tmp_path_factory.mktemp("press")
    for seed in (0, 1):
        assert _main("sim", "flat-press", "--seed", str(seed), "--out", str(d / f"p{seed}.mcap")) == 0
    assert _main("equilibrate", str(d / "p0.mcap"), "-o", str(d / "ref.json")) == 0
    assert _main("equilibrate", str(d / "p1.mcap"), "--reference", str(d / "ref.json"), "-o", str(d / "s1.json")) == 0
    return d


def _frames(path) -> np.ndarray:
    return np.stack([RawFrame.decode(m.data).adc for m in read_messages(path, topics=["raw"])]).astype(np.float64)


def test_flat_press_is_the_patch_at_rest_then_pressed_everywhere(presses):
    a = _frames(presses / "p0.mcap")
    assert a.shape == (80, 10, 10)
    rest, pressed = a[:40].mean(0), a[50:].mean(0)
    assert np.all(pressed > rest + 20)  # every taxel's resistance falls under the press (sensor_high: counts rise)
    assert np.abs(a[:40] - rest).max() < 30  # at rest: noise only
    b = _frames(presses / "p1.mcap")
    assert not np.allclose(a, b)  # another patch


def test_sensitivity_is_the_response_over_the_reference_patch(presses):
    ref, s1 = load_sensitivity(presses / "ref.json", need_map=False), load_sensitivity(presses / "s1.json")
    assert "sensitivity" not in ref["patches"][0] and ref["press_kpa"] == 1.0

    def response(path):  # the documented formula, independently: median (R0 - R) / R0 after 40 rest + 10 settling
        r = adc_to_resistance(_frames(path), 10_000.0)
        r0 = np.median(r[:40], 0)
        return np.median((r0 - r[50:]) / r0, 0)

    np.testing.assert_allclose(ref["patches"][0]["response"], response(presses / "p0.mcap"), rtol=1e-12)
    want = response(presses / "p1.mcap") / response(presses / "p0.mcap")
    np.testing.assert_allclose(s1["patches"][0]["sensitivity"], want, rtol=1e-12)
    assert 0.7 < want.min() < 0.97 and 1.03 < want.max() < 1.5  # another patch: its taxels read 10-30% apart
    # a patch against itself is exactly 1
    assert _main("equilibrate", str(presses / "p0.mcap"), "--reference", str(presses / "ref.json"),
                 "-o", str(presses / "self.json")) == 0
    np.testing.assert_array_equal(load_sensitivity(presses / "self.json")["patches"][0]["sensitivity"], 1.0)


def test_the_calibrate_stage_divides_its_output_by_the_sensitivity(presses):
    msgs = [RawFrame.decode(m.data) for m in read_messages(presses / "p1.mcap", topics=["raw"])]
    params = {"baseline_frames": 40}
    plain = np.stack([f.values for f in run_stage("calibrate", params, inputs=[("raw", m) for m in msgs])["out"]])
    eq = np.stack([f.values for f in run_stage("calibrate", {**params, "sensitivity_file": str(presses / "s1.json")},
                                               inputs=[("raw", m) for m in msgs])["out"]])
    sens = load_sensitivity(presses / "s1.json")["patches"][0]["sensitivity"]
    np.testing.assert_allclose(eq, (plain / sens).astype(np.float32), rtol=1e-6)
    # the other patch, equilibrated, reads the press as the reference patch does
    ref = np.asarray(load_sensitivity(presses / "ref.json", need_map=False)["patches"][0]["response"])
    settled = np.median(eq[10:], 0)
    assert np.abs(settled - ref).max() < 0.1 * np.abs(np.median(plain[10:], 0) - ref).max() + 1e-4


def test_equilibration_of_a_patch_read_with_other_gains_restores_the_reference_reading():
    """A second patch: after equilibration a graded pattern of pressures (0.5-1.5 kPa across the patch, a
    bend's kind of signal) reads at least twice as close to the reference patch's reading as without."""
    a, b = SensorModel(seed=0), SensorModel(seed=1)
    T = 60
    zero = np.zeros((T, 10, 10, 2, 2))
    ramp = np.linspace(0.0, 1.5, 20)
    kpa = np.concatenate([np.zeros((40, 10, 10)), ramp[:, None, None] * np.broadcast_to(np.linspace(0.5, 1.5, 10), (10, 10))[None]])
    t = np.arange(T) / 200.0

    def y(model, p):
        r = adc_to_resistance(model.simulate(zero, zero, p, t).astype(np.float64), 10_000.0)
        r0 = np.median(r[:40], 0)
        return (r0 - r[40:]) / r0

    flat = np.concatenate([np.zeros((40, 10, 10)), np.ones((20, 10, 10))])
    sens = np.median(y(b, flat)[10:], 0) / np.median(y(a, flat)[10:], 0)
    ya, yb = y(a, kpa)[-5:].mean(0), y(b, kpa)[-5:].mean(0)
    raw_err = np.abs(yb / ya - 1).max()
    eq_err = np.abs(yb / sens / ya - 1).max()
    assert raw_err > 0.1 and eq_err < 0.5 * raw_err, (raw_err, eq_err)


def test_bad_input_is_one_clear_line(presses, tmp_path):
    def err(*args):
        proc = cli(*args, cwd=tmp_path)
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and not ln.startswith("tactoflow: warning")]
        assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
        return lines[0]

    p0, ref = str(presses / "p0.mcap"), str(presses / "ref.json")
    assert "pressed at 1 kPa, this recording at 3" in err("equilibrate", p0, "--reference", ref, "--press-kpa", "3", "-o", "x.json")
    assert "but 40 at rest + 60 settling + at least 5 pressed" in err("equilibrate", p0, "--settle", "60", "-o", "x.json")
    assert "press harder, or mask a dead taxel" in err("equilibrate", p0, "--min-response", "0.5", "-o", "x.json")
    assert "sensitivity file nope.json not found" in err("equilibrate", p0, "--reference", "nope.json", "-o", "x.json")
    assert "flat-press writes one recording; give FILE.mcap" in err("sim", "flat-press", "--out", "dir/")
    assert "--press-kpa applies to the flat-press scene only" in err("sim", "pneunet-bend", "--press-kpa", "2", "--out", "x.mcap")
    assert "give 0 < KPA <= 100" in err("sim", "flat-press", "--press-kpa", "0", "--out", "x.mcap")
    (tmp_path / "bad.json").write_text(json.dumps({"format": "tactoflow-calibration", "version": 1}))
    with pytest.raises(TactoflowError, match="is not 'tactoflow-sensitivity' version 1; re-create it"):
        load_sensitivity(tmp_path / "bad.json")
    # the stage refuses a reference file (no map) and a map of another grid, each in one line
    msgs = [RawFrame.decode(m.data) for m in read_messages(p0, topics=["raw"])][:45]
    with pytest.raises(TactoflowError, match="a reference response without a sensitivity map; equilibrate this patch"):
        run_stage("calibrate", {"baseline_frames": 40, "sensitivity_file": ref}, inputs=[("raw", m) for m in msgs])
    doc = json.loads((presses / "s1.json").read_text())
    doc["patches"]["0"] = {k: np.ones((8, 8)).tolist() for k in ("response", "sensitivity")}
    (tmp_path / "s8.json").write_text(json.dumps(doc))
    with pytest.raises(TactoflowError, match=r"frame is \(10, 10\) but the sensitivity map is \(8, 8\)"):
        run_stage("calibrate", {"baseline_frames": 40, "sensitivity_file": str(tmp_path / "s8.json")},
                  inputs=[("raw", m) for m in msgs])
    doc["patches"] = {"3": doc["patches"]["0"]}
    (tmp_path / "s3.json").write_text(json.dumps(doc))
    with pytest.raises(TactoflowError, match="patch 0 has no sensitivity map in"):
        run_stage("calibrate", {"baseline_frames": 40, "sensitivity_file": str(tmp_path / "s3.json")},
                  inputs=[("raw", m) for m in msgs])


def test_the_shipped_reference_is_the_simulated_training_patch(tmp_path):
    """checkpoints/patch_press_seed0.json: the patch every dataset here is read with (seed 0), at 1 kPa."""
    from pathlib import Path

    shipped = Path(__file__).resolve().parent.parent / "checkpoints" / "patch_press_seed0.json"
    assert _main("sim", "flat-press", "--seed", "0", "--out", str(tmp_path / "p.mcap")) == 0
    assert _main("equilibrate", str(tmp_path / "p.mcap"), "-o", str(tmp_path / "r.json")) == 0
    a, b = (load_sensitivity(p, need_map=False) for p in (shipped, tmp_path / "r.json"))
    assert a["press_kpa"] == b["press_kpa"] == 1.0
    np.testing.assert_array_equal(a["patches"][0]["response"], b["patches"][0]["response"])
