"""The filter stages against scipy.signal (sosfilt, medfilt2d) to 1e-6, on random and real textile frames."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from tactoflow.errors import TactoflowError
from tactoflow.messages import RawFrame, TactileFrame
from tactoflow.stages.filters import adc_to_resistance, resistance_to_adc
from tactoflow.testing import run_stage

CLOTHS = ["obj-1-cloths", "sit-1-cloths", "stair-1-cloths", "stand-4-cloths"]
PANTS = ["obj-1-pants", "sit-1-pants", "stair-1-pants", "stand-4-pants"]


def _frames(stack: np.ndarray, period_ns: int = 5_000_000) -> list[TactileFrame]:
    return [TactileFrame(patch_id=0, time_ns=i * period_ns, seq=i, values=v.astype(np.float32)) for i, v in enumerate(stack)]


def _sosfilt_ref(x: np.ndarray, order: int, cutoff: float, fs: float) -> np.ndarray:
    """[T, H, W] -> [T, H, W]: scipy's sosfilt along time, steady-state start (what the stage promises)."""
    flat = x.reshape(len(x), -1).astype(np.float64)
    sos = signal.butter(order, cutoff, fs=fs, output="sos")
    zi = signal.sosfilt_zi(sos)[:, :, None] * flat[0][None, None, :]
    return signal.sosfilt(sos, flat, axis=0, zi=zi)[0].reshape(x.shape)


def _real(assets_dir, names) -> np.ndarray:
    """The textile frames normalised to [0, 1] (as a calibrated map), [T, H, W]."""
    return np.stack([np.load(assets_dir / "tactile" / f"{n}.npy") for n in names]) / 500.0


@pytest.mark.parametrize("order,cutoff,fs", [(2, 10, 200), (4, 8, 500), (3, 12, 300)], ids=["o2-10Hz-200", "o4-8Hz-500", "o3-12Hz-300"])
def test_filters_iir_matches_sosfilt_random(order, cutoff, fs):
    x = np.random.default_rng(order).standard_normal((300, 10, 10)).astype(np.float32)
    out = run_stage("iir_lowpass", {"order": order, "cutoff_hz": cutoff, "sample_rate_hz": fs},
                    inputs=[("in", f) for f in _frames(x)])["out"]
    got = np.stack([o.values for o in out])
    np.testing.assert_allclose(got, _sosfilt_ref(x, order, cutoff, fs), rtol=0, atol=1e-6)


def test_filters_iir_matches_sosfilt_on_real_textile_frames(assets_dir):
    # the four recordings of each garment, cycled as a step sequence: [T, 56, 40] and [T, 64, 32]
    for names in (CLOTHS, PANTS):
        x = np.repeat(_real(assets_dir, names), 25, axis=0)  # each frame held 25 samples, T = 100
        out = run_stage("iir_lowpass", {"cutoff_hz": 10, "sample_rate_hz": 200},
                        inputs=[("in", f) for f in _frames(x)])["out"]
        got = np.stack([o.values for o in out])
        ref = _sosfilt_ref(x, 2, 10, 200)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6)
        assert np.abs(got - x).max() > 0.1  # it really filtered the steps


def test_filters_iir_designs_for_the_measured_rate():
    x = np.random.default_rng(1).standard_normal((60, 4, 4)).astype(np.float32)
    frames = _frames(x, period_ns=2_500_000)  # 400 Hz, while the parameter claims 200
    out, ctx = run_stage("iir_lowpass", {"cutoff_hz": 10, "sample_rate_hz": 200, "measure_rate": True, "measure_frames": 10},
                         inputs=[("in", f) for f in frames], return_context=True)
    got = np.stack([o.values for o in out["out"]])
    assert len(got) == 60 and [o.seq for o in out["out"]] == list(range(60))  # held frames come out, in order
    np.testing.assert_allclose(got, _sosfilt_ref(x, 2, 10, 400), rtol=0, atol=1e-6)
    assert any("measured 400.0 Hz" in line and "sample_rate_hz says 200" in line for line in ctx.logs)


def test_filters_iir_refuses_cutoff_above_nyquist_of_measured_rate():
    frames = _frames(np.zeros((10, 2, 2), np.float32), period_ns=20_000_000)  # 50 Hz
    with pytest.raises(TactoflowError, match="below half the sample rate"):
        run_stage("iir_lowpass", {"cutoff_hz": 30, "measure_rate": True, "measure_frames": 5}, inputs=[("in", f) for f in frames])


def test_filters_median_matches_medfilt2d_random_and_real(assets_dir):
    rng = np.random.default_rng(0)
    stack = [rng.standard_normal((10, 10)) for _ in range(5)]
    stack += [np.load(assets_dir / "tactile" / f"{n}.npy") / 500.0 for n in CLOTHS + PANTS]
    for v in stack:
        (o,) = run_stage("median", {"size": 3, "mode": "constant"}, inputs=[("in", _frames(v[None])[0])])["out"]
        ref = signal.medfilt2d(v.astype(np.float32).astype(np.float64), kernel_size=3)
        np.testing.assert_allclose(o.values, ref, rtol=0, atol=1e-6)
    sparse = np.load(assets_dir / "tactile" / "obj-1-pants.npy")  # 97 % zeros: isolated spikes vanish
    (o,) = run_stage("median", {"size": 3, "mode": "constant"}, inputs=[("in", _frames(sparse[None])[0])])["out"]
    assert np.count_nonzero(o.values) < np.count_nonzero(sparse)


@pytest.mark.parametrize("divider", ["sensor_high", "sensor_low"])
def test_filters_divider_with_vref_round_trips(divider):
    r = np.geomspace(500, 200_000, 100).reshape(10, 10)
    counts = resistance_to_adc(r, 10_000, divider, vcc_v=3.3, vref_v=3.1)
    np.testing.assert_allclose(adc_to_resistance(counts, 10_000, divider, vcc_v=3.3, vref_v=3.1)[counts < 4094], r[counts < 4094], rtol=1e-9)
    # by hand: V = 3.1 * c / 4095; sensor_high R = R_ref (3.3 / V - 1)
    c = 2000.0
    v = 3.1 * c / 4095
    want = 10_000 * (3.3 / v - 1) if divider == "sensor_high" else 10_000 * v / (3.3 - v)
    assert adc_to_resistance(np.array([c]), 10_000, divider, vcc_v=3.3, vref_v=3.1)[0] == pytest.approx(want, rel=1e-12)


def test_filters_calibrate_uses_vref_and_two_point_file(tmp_path):
    import json

    r_true = np.full((10, 10), 20_000.0)
    ideal = resistance_to_adc(r_true, 10_000, vcc_v=3.3, vref_v=3.1)
    gain = np.linspace(0.9, 1.1, 100).reshape(10, 10)
    offset = np.linspace(-20, 20, 100).reshape(10, 10)
    raw = np.rint((ideal - offset) / gain).astype(np.uint16)  # what a mis-trimmed channel reads
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"format": "tactoflow-calibration", "version": 1, "r_ref_ohm": 10_000.0, "vcc_v": 3.3, "vref_v": 3.1,
                               "patches": {"0": {"gain": gain.tolist(), "offset": offset.tolist(), "r0_ohm": r_true.tolist()}}}))
    frame = RawFrame(patch_id=0, seq=0, device_time_us=0, host_time_ns=1, adc=raw)
    (o,) = run_stage("calibrate", {"calibration_file": str(cal), "vref_v": 3.1}, inputs=[("raw", frame)])["out"]
    assert np.abs(o.values).max() < 0.003  # at rest: 0 within one count's worth
    with pytest.raises(TactoflowError, match="captured with vref_v=3.1 but this stage has vref_v=3.3"):
        run_stage("calibrate", {"calibration_file": str(cal)}, inputs=[("raw", frame)])
