"""`tactoflow calibrate`: resting R0 from a running source (emulator on a pty) or an MCAP, loaded by the calibrate stage."""

from __future__ import annotations

import json
import shutil
import textwrap

import numpy as np
import pytest

from tactoflow.messages import RawFrame
from tactoflow.pipeline import parse_pipeline
from tactoflow.recording import Recorder
from tactoflow.stages.filters import adc_to_resistance, load_calibration, resistance_to_adc
from tactoflow.testing import run_stage

from .helpers import cli

pytestmark = pytest.mark.timeout(60)


def _field(tmp_path, r: np.ndarray):
    f = tmp_path / "rest.txt"
    f.write_text("\n".join(" ".join("inf" if np.isinf(x) else f"{x:g}" for x in row) for row in r) + "\n")
    return f


def _emulated_pipeline(tmp_path, field) -> str:
    text = textwrap.dedent(f"""\
        name: cal
        stages:
          - id: patch
            plugin: sensor_esp32
            params: {{emulate: true, rate_hz: 500, patch_id: 2, emulator_args: [--field, "{field}", --noise, "0", --r-ref, "4700"]}}
            outputs: {{raw: raw}}
          - id: calib
            plugin: calibrate
            params: {{r_ref_ohm: 4700}}
            inputs: {{raw: raw}}
            outputs: {{out: tactile}}
        """)
    p = tmp_path / "cal.yaml"
    p.write_text(text)
    return str(p)


def test_calibrate_captures_r0_from_the_emulator_and_the_stage_loads_it(tmp_path):
    if shutil.which("gcc") is None or shutil.which("make") is None:
        pytest.skip("gcc/make not installed: cannot build the firmware emulator")
    r = 15_000 + 500 * np.arange(100, dtype=np.float64).reshape(10, 10)  # ohm, a known resting field
    r[4, 6] = np.inf  # an open electrode
    pipe = _emulated_pipeline(tmp_path, _field(tmp_path, r))
    out = tmp_path / "calib.json"
    proc = cli("calibrate", pipe, "-o", str(out), "--frames", "100", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "patch 2: 100 frames 10x10" in proc.stdout and "dead [(4, 6)]" in proc.stdout
    assert "--set calib.calibration_file=" in proc.stdout
    doc = json.loads(out.read_text())
    assert doc["format"] == "tactoflow-calibration" and doc["r_ref_ohm"] == 4700 and list(doc["patches"]) == ["2"]
    r0 = np.array(doc["patches"]["2"]["r0_ohm"])
    counts = np.floor(4095 * 4700 / (4700 + r) + 0.5)  # what the firmware's divider gives, exactly (noise 0)
    live = np.isfinite(r)
    np.testing.assert_allclose(r0[live], adc_to_resistance(counts, 4700)[live], rtol=1e-12)
    np.testing.assert_allclose(r0[live], r[live], rtol=0.02)  # quantisation of 12 bits near 20-65 kOhm
    # the stage, loading the file, starts at 0 on the first frame: no baseline frames are taken
    frame = RawFrame(patch_id=2, seq=0, device_time_us=0, host_time_ns=1, adc=counts.astype(np.uint16))
    res, ctx = run_stage("calibrate", {"calibration_file": str(out), "r_ref_ohm": 4700}, inputs=[("raw", frame)], return_context=True)
    assert "baseline_frames" not in ctx.counters
    np.testing.assert_allclose(res["out"][0].values[live], 0.0, atol=1e-6)
    assert load_calibration(str(out)).patches[2].dead == ((4, 6),)


def _write_mcap(path, frames):
    rec = Recorder(path)
    rec.add_topic("raw", RawFrame)
    for f in frames:
        rec.write("raw", f.encode(), f.host_time_ns, f.host_time_ns)
    rec.close()


def test_calibrate_from_mcap_with_two_point_loads(tmp_path):
    rng = np.random.default_rng(0)
    gain = rng.uniform(0.9, 1.1, (10, 10))  # each channel's ADC is mis-trimmed differently
    offset = rng.uniform(-30, 30, (10, 10))

    def reads(r_ohm, n=20, noise=0.0):
        ideal = resistance_to_adc(r_ohm, 10_000)
        return [RawFrame(patch_id=0, seq=i, device_time_us=i * 2000, host_time_ns=10**9 + i * 2_000_000,
                         adc=np.rint((ideal - offset) / gain + rng.normal(0, noise, (10, 10))).clip(0, 4095).astype(np.uint16))
                for i in range(n)]

    r_rest = rng.uniform(15_000, 25_000, (10, 10))
    _write_mcap(tmp_path / "low.mcap", reads(np.full((10, 10), 2_200.0)))
    _write_mcap(tmp_path / "high.mcap", reads(np.full((10, 10), 47_000.0)))
    _write_mcap(tmp_path / "rest.mcap", reads(r_rest, n=60, noise=1.0))
    out = tmp_path / "c.json"
    proc = cli("calibrate", str(tmp_path / "rest.mcap"), "-o", str(out), "--load", f"2200={tmp_path / 'low.mcap'}",
               "--load", f"47000={tmp_path / 'high.mcap'}")
    assert proc.returncode == 0, proc.stderr
    assert "two-point gain/offset fitted" in proc.stdout
    cal = load_calibration(str(out)).patches[0]
    np.testing.assert_allclose(cal.r0_ohm, r_rest, rtol=0.01)  # the true resting resistances, through the bad ADC
    assert cli("calibrate", str(tmp_path / "rest.mcap"), "-o", str(tmp_path / "u.json")).returncode == 0
    uncorrected = np.array(json.loads((tmp_path / "u.json").read_text())["patches"]["0"]["r0_ohm"])
    assert np.abs(uncorrected / r_rest - 1).max() > 0.05  # without the two loads it is visibly off


@pytest.mark.parametrize("args,needle", [
    (["missing.mcap", "-o", "x.json"], "no such file"),
    (["{rest}", "-o", "x.json", "--load", "2200={rest}"], "needs exactly two"),
    (["{rest}", "-o", "x.json", "--topic", "nope"], "no RawFrame topic 'nope'"),
    (["{pipe}", "-o", "x.json", "--stage", "calib"], "not a RawFrame source"),
], ids=["missing", "one-load", "bad-topic", "not-a-source"])
def test_calibrate_user_errors_are_one_line(tmp_path, args, needle):
    _write_mcap(tmp_path / "rest.mcap", [RawFrame(0, i, i, i + 1, np.full((10, 10), 1365, np.uint16)) for i in range(5)])
    pipe = tmp_path / "p.yaml"
    pipe.write_text("name: p\nstages:\n  - {id: patch, plugin: sim_patch, outputs: {raw: raw}}\n"
                    "  - {id: calib, plugin: calibrate, inputs: {raw: raw}, outputs: {out: t}}\n")
    parse_pipeline(pipe.read_text())
    proc = cli("calibrate", *[a.format(rest=tmp_path / "rest.mcap", pipe=pipe) for a in args], cwd=tmp_path)
    assert proc.returncode == 2 and needle in proc.stderr and proc.stderr.strip().count("\n") == 0, proc.stderr


def test_calibration_file_errors_name_the_fix(tmp_path):
    from tactoflow.errors import TactoflowError

    bad = tmp_path / "bad.json"
    bad.write_text("not json")
    with pytest.raises(TactoflowError, match="not valid JSON"):
        load_calibration(str(bad))
    bad.write_text(json.dumps({"format": "tactoflow-calibration", "version": 1, "patches": {"0": {"r0_ohm": [[0.0, 1.0]]}}}))
    with pytest.raises(TactoflowError, match="re-capture the baseline at rest"):
        load_calibration(str(bad))
    bad.write_text(json.dumps({"format": "pickle", "version": 1}))
    with pytest.raises(TactoflowError, match="expected 'tactoflow-calibration'"):
        load_calibration(str(bad))
