"""tactoflow.testing drives one stage with no transport; the built-in filters do what they claim."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage, signal

from tactoflow.errors import TactoflowError
from tactoflow.messages import RawFrame, TactileFrame
from tactoflow.stage import ParamError
from tactoflow.stages.filters import adc_to_resistance
from tactoflow.testing import make_stage, run_stage


def _frames(n, shape=(10, 10), seed=0):
    rng = np.random.default_rng(seed)
    return [TactileFrame(patch_id=0, time_ns=i, seq=i, values=rng.standard_normal(shape).astype(np.float32)) for i in range(n)]


def test_harness_median_matches_scipy():
    frames = _frames(3)
    out = run_stage("median", {"size": 3}, inputs=[("in", f) for f in frames])["out"]
    for f, o in zip(frames, out):
        np.testing.assert_array_equal(o.values, ndimage.median_filter(f.values, size=3, mode="nearest"))


def test_harness_lowpass_equals_batch_filter():
    frames = _frames(200, (2, 3))
    out = run_stage("iir_lowpass", {"cutoff_hz": 10, "sample_rate_hz": 200}, inputs=[("in", f) for f in frames])["out"]
    x = np.stack([f.values.reshape(-1) for f in frames]).astype(np.float64)  # [T, 6]
    sos = signal.butter(2, 10, fs=200, output="sos")
    zi = signal.sosfilt_zi(sos)[:, :, None] * x[0][None, None, :]
    ref, _ = signal.sosfilt(sos, x, axis=0, zi=zi)
    got = np.stack([o.values.reshape(-1) for o in out])
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6)


def test_harness_calibrate_inverts_the_divider():
    r_true = np.full((10, 10), 20_000.0)
    r_true[3, 4] = 5_000.0
    adc = np.rint(4095 * 10_000 / (10_000 + r_true)).astype(np.uint16)
    rest = np.rint(4095 * 10_000 / (10_000 + np.full((10, 10), 20_000.0))).astype(np.uint16)
    frames = [RawFrame(patch_id=0, seq=i, device_time_us=i, host_time_ns=i, adc=rest) for i in range(4)]
    frames.append(RawFrame(patch_id=0, seq=4, device_time_us=4, host_time_ns=4, adc=adc))
    out, ctx = run_stage("calibrate", {"baseline_frames": 4}, inputs=[("raw", f) for f in frames], return_context=True)
    assert ctx.counters["baseline_frames"] == 4
    (only,) = out["out"]
    np.testing.assert_allclose(only.values[3, 4], (20_000 - 5_000) / 20_000, atol=0.01)
    assert abs(only.values[0, 0]) < 1e-6
    np.testing.assert_allclose(adc_to_resistance(adc, 10_000)[3, 4], 5_000, rtol=0.01)


def test_harness_source_runs_finite():
    out = run_stage("sim_patch", {"frames": 7, "realtime": False, "rate_hz": 500})
    raw = out["raw"]
    assert [m.seq for m in raw] == list(range(7))
    assert [m.device_time_us for m in raw] == [i * 2000 for i in range(7)]
    assert all(m.adc.dtype == np.uint16 and m.adc.shape == (10, 10) for m in raw)


def test_harness_live_param_set_and_refusal():
    stage = make_stage("iir_lowpass", {})
    stage.start(None)
    assert stage.set_param("cutoff_hz", 8) == 8.0
    with pytest.raises(ParamError, match="not live-settable"):
        stage.set_param("order", 3)
    with pytest.raises(ParamError, match="expects a number"):
        stage.set_param("cutoff_hz", "low")
    with pytest.raises(TactoflowError, match="below half the sample rate"):
        stage.set_param("cutoff_hz", 150)


def test_harness_unknown_port_is_an_error():
    with pytest.raises(TactoflowError, match="no input port 'inn'"):
        run_stage("median", {}, inputs=[("inn", _frames(1)[0])])
