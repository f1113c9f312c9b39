"""dead_channel: neighbour interpolation equals its loop twin, keeps live taxels, works on real textile frames."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.messages import TactileFrame
from tactoflow.pipeline import PipelineError, parse_pipeline
from tactoflow.stages.deadchannel import interpolate_dead, interpolate_dead_reference
from tactoflow.testing import run_stage


@pytest.mark.parametrize("seed,conn,frac", [(0, 8, 0.05), (1, 4, 0.2), (2, 8, 0.5), (3, 4, 0.9)],
                         ids=["8-sparse", "4-some", "8-half", "4-mostly-dead"])
def test_deadchannel_fast_equals_reference(seed, conn, frac):
    rng = np.random.default_rng(seed)
    v = rng.standard_normal((12, 9))
    dead = rng.random((12, 9)) < frac
    fast, left = interpolate_dead(v, dead, conn)
    ref, left_ref = interpolate_dead_reference(v, dead, conn)
    np.testing.assert_allclose(fast, ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(left, left_ref)
    np.testing.assert_array_equal(fast[~dead], v[~dead])  # live taxels untouched


def test_deadchannel_on_real_textile_frames(assets_dir):
    rng = np.random.default_rng(7)
    for path in sorted((assets_dir / "tactile").glob("*.npy")):
        truth = np.load(path) / 500.0  # [H, W]
        dead = np.zeros(truth.shape, bool)
        live = np.argwhere(truth > 0)
        pick = live[rng.choice(len(live), size=max(1, len(live) // 10), replace=False)]
        dead[tuple(pick.T)] = True
        broken = truth.copy()
        broken[dead] = np.nan  # what a broken joint looks like after calibration
        (o,), ctx = (lambda r: (r[0]["out"], r[1]))(run_stage("dead_channel", {}, inputs=[("in", TactileFrame(0, 0, broken.astype(np.float32)))],
                                                              return_context=True))
        ref, _ = interpolate_dead_reference(truth, dead)
        np.testing.assert_allclose(o.values, ref, rtol=0, atol=1e-6, err_msg=path.name)
        np.testing.assert_array_equal(o.values[~dead], truth[~dead].astype(np.float32))
        assert ctx.counters["interpolated"] == dead.sum() and ctx.counters["nonfinite"] == dead.sum()
        # better than zeroing the dead taxels
        assert np.abs(o.values - truth)[dead].mean() < np.abs(truth[dead]).mean(), path.name


def test_deadchannel_from_calibration_file_and_params(tmp_path):
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"format": "tactoflow-calibration", "version": 1, "patches": {"2": {"dead": [[0, 0]]}}}))
    v = np.arange(100, dtype=np.float32).reshape(10, 10)
    frames = [TactileFrame(2, 0, v), TactileFrame(5, 1, v)]
    out, ctx = run_stage("dead_channel", {"channels": [[9, 9]], "calibration_file": str(cal)},
                         inputs=[("in", f) for f in frames], return_context=True)
    a, b = out["out"]
    assert a.values[0, 0] == pytest.approx((1 + 10 + 11) / 3) and a.values[9, 9] == pytest.approx((88 + 89 + 98) / 3)
    assert b.values[0, 0] == 0  # patch 5 has no dead list in the file, only the [9, 9] parameter
    assert ctx.counters["interpolated"] == 3


def test_deadchannel_all_dead_is_counted_not_invented():
    v = np.full((3, 3), np.nan, np.float32)
    out, ctx = run_stage("dead_channel", {}, inputs=[("in", TactileFrame(0, 0, v))], return_context=True)
    assert np.all(out["out"][0].values == 0) and ctx.counters["unfillable"] == 9


def test_deadchannel_bad_channels_are_refused():
    with pytest.raises(TactoflowError, match="outside patch 0's 10x10 grid"):
        run_stage("dead_channel", {"channels": [[10, 2]]}, inputs=[("in", TactileFrame(0, 0, np.zeros((10, 10), np.float32)))])
    text = "name: d\nstages:\n  - id: m\n    plugin: dead_channel\n    params: {channels: [[1, 2, 3]]}\n    inputs: {in: t}\n    outputs: {out: o}\ntopics: {t: TactileFrame}\n"
    with pytest.raises(PipelineError, match="not a \\[row, col\\] pair"):
        parse_pipeline(text, "d.yaml")
