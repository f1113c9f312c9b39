"""tile: N patches -> one H x W frame by layout and timestamp; missing/late patches marked, never misaligned."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.messages import TactileFrame
from tactoflow.pipeline import PipelineError, parse_pipeline
from tactoflow.recording import read_messages
from tactoflow.runtime import run_pipeline
from tactoflow.testing import run_stage

LAYOUT = [{"patch": 0, "row": 0, "col": 0, "rotation": 0}, {"patch": 1, "row": 0, "col": 10, "rotation": 90},
          {"patch": 2, "row": 10, "col": 0, "rotation": 180}, {"patch": 3, "row": 10, "col": 10, "rotation": 270}]
MS = 1_000_000


def _patch(pid: int, k: int) -> np.ndarray:
    """A patch image that says who it is and which way up it is: [10, 10]."""
    return (1000 * pid + 100 * k + np.arange(100).reshape(10, 10)).astype(np.float32)


def _f(pid: int, k: int, t_ms: float) -> TactileFrame:
    return TactileFrame(patch_id=pid, time_ns=int(t_ms * MS), seq=k, values=_patch(pid, k))


def test_tile_places_and_rotates_each_patch():
    rng = np.random.default_rng(0)
    frames = [_f(p, k, 5 * k + rng.uniform(-0.4, 0.4)) for k in range(3) for p in rng.permutation(4)]
    out, ctx = run_stage("tile", {"layout": LAYOUT}, inputs=[("in", f) for f in frames], return_context=True)
    tiles = out["out"]
    assert len(tiles) == 3  # each set goes out as soon as its fourth patch arrives
    for k, t in enumerate(tiles):
        assert t.values.shape == (20, 20) and t.stale == () and t.seq == k
        np.testing.assert_array_equal(t.values[:10, :10], _patch(0, k))
        np.testing.assert_array_equal(t.values[:10, 10:], np.rot90(_patch(1, k), 1))
        np.testing.assert_array_equal(t.values[10:, :10], np.rot90(_patch(2, k), 2))
        np.testing.assert_array_equal(t.values[10:, 10:], np.rot90(_patch(3, k), 3))
        assert abs(t.time_ns - 5 * k * MS) < 0.5 * MS
    assert ctx.counters["tiles"] == 3 and "stale_patches" not in ctx.counters


@pytest.mark.parametrize("missing", ["hold", "invalid"])
def test_tile_missing_patch_is_marked_held_or_invalid(missing):
    layout = LAYOUT[:2]
    frames = [_f(0, 0, 0), _f(1, 0, 0.2), _f(0, 1, 5)]  # patch 1 drops frame 1
    frames += [_f(0, k, 5 * k) for k in range(2, 8)]  # ... and is gone 30 ms later
    out, ctx = run_stage("tile", {"layout": layout, "missing": missing, "max_wait_ms": 12, "fill_value": -1},
                         inputs=[("in", f) for f in frames], return_context=True)
    tiles = out["out"]
    assert tiles[0].stale == () and all(t.stale == (1,) for t in tiles[1:])
    for k, t in enumerate(tiles):
        np.testing.assert_array_equal(t.values[:, :10], _patch(0, k))  # never another patch's frame in its place
        if k:
            expect = np.rot90(_patch(1, 0), 1) if missing == "hold" else np.full((10, 10), -1, np.float32)
            np.testing.assert_array_equal(t.values[:, 10:], expect)
    assert ctx.counters["stale_patches"] == ctx.counters["stale_patch1"] == len(tiles) - 1


def test_tile_pairs_within_tolerance_only():
    frames = [_f(0, 0, 0), _f(1, 0, 3.0), _f(0, 1, 5), _f(1, 1, 8), _f(0, 2, 10), _f(1, 2, 13), _f(0, 3, 40), _f(1, 3, 43)]
    out = run_stage("tile", {"layout": LAYOUT[:2], "tolerance_ms": 1.0, "max_wait_ms": 4}, inputs=[("in", f) for f in frames])["out"]
    # 3 ms apart is not "together": every set is half stale, and patch 0's frames never carry patch 1's neighbour
    assert all(len(t.stale) == 1 for t in out)
    out = run_stage("tile", {"layout": LAYOUT[:2], "tolerance_ms": 3.5, "max_wait_ms": 4}, inputs=[("in", f) for f in frames])["out"]
    assert [t.stale for t in out] == [(), (), (), ()]


def test_tile_counts_late_and_unknown_frames():
    frames = [_f(0, 0, 0), _f(1, 0, 0), _f(0, 1, 5), _f(1, 1, 5), _f(0, 2, 10), _f(1, 2, 10), _f(1, 0, 0.1), _f(9, 0, 10)]
    out, ctx = run_stage("tile", {"layout": LAYOUT[:2]}, inputs=[("in", f) for f in frames], return_context=True)
    assert ctx.counters["late_frames"] == 1 and ctx.counters["unknown_patch"] == 1
    assert len(out["out"]) == 3


@pytest.mark.parametrize("layout,needle", [
    ([{"patch": 0, "row": 0, "col": 0}, {"patch": 1, "row": 5, "col": 5}], "overlap at taxel"),
    ([{"patch": 0, "rotation": 45}], "rotation 45 is not one of"),
    ([{"patch": 0}, {"patch": 0, "col": 10}], "appear twice"),
    ([{"patch": 0, "angle": 90}], "unknown key"),
    ([], "'layout' is empty"),
], ids=["overlap", "rotation", "duplicate", "unknown-key", "empty"])
def test_tile_bad_layout_names_the_field(layout, needle):
    text = textwrap.dedent(f"""\
        name: t
        topics: {{a: TactileFrame}}
        stages:
          - id: tile
            plugin: tile
            params: {{layout: {layout!r}}}
            inputs: [a]
            outputs: {{out: tiled}}
        """).replace("'", '"')
    with pytest.raises(PipelineError, match=needle) as e:
        parse_pipeline(text, "t.yaml")
    assert str(e.value).startswith("t.yaml:6:")


def test_tile_wrong_patch_shape_is_an_error():
    with pytest.raises(TactoflowError, match="fix patch_shape"):
        run_stage("tile", {"layout": LAYOUT[:1]}, inputs=[("in", TactileFrame(0, 0, np.zeros((8, 8), np.float32)))])


def test_tile_in_a_pipeline_of_two_synchronised_patches(tmp_path):
    text = "name: tiles\nstages:\n"
    for pid in (0, 1):
        text += (f"  - {{id: patch{pid}, plugin: sim_patch, outputs: {{raw: raw{pid}}}, params: {{patch_id: {pid}, frames: 120, "
                 f"realtime: false, start_time_ns: 1000000000000, seed: {pid}}}}}\n"
                 f"  - {{id: cal{pid}, plugin: calibrate, params: {{baseline_frames: 10}}, outputs: {{out: cal{pid}}}, "
                 f"inputs: {{raw: {{topic: raw{pid}, policy: block, queue: 256}}}}}}\n")
    # the sources run unpaced in two threads, so one may be 120 frames ahead: wait and queue that long
    text += ("  - {id: tile, plugin: tile, outputs: {out: tiled}, params: {patch_id: 7, max_wait_ms: 10000, max_pending: 256, layout: [{patch: 0, row: 0, col: 0}, "
             "{patch: 1, row: 0, col: 10, rotation: 180}]}, inputs: {cal0: {topic: cal0, policy: block, queue: 256}, "
             "cal1: {topic: cal1, policy: block, queue: 256}}}\n"
             f"  - {{id: rec, plugin: record, params: {{path: '{tmp_path / 't.mcap'}'}}, "
             "inputs: {tiled: {topic: tiled, policy: block, queue: 256}}}\n")
    spec = parse_pipeline(text, "tiles.yaml")
    final = run_pipeline(spec, use_transport=False, install_signals=False, duration=30)
    tiled = [TactileFrame.decode(m.data) for m in read_messages(tmp_path / "t.mcap")]
    assert len(tiled) == 110 and all(t.values.shape == (10, 20) and t.patch_id == 7 and not t.stale for t in tiled)
    assert [t.seq for t in tiled] == list(range(110))
    assert final["stages"]["tile"]["counters"] == {"tiles": 110}
    assert [t.time_ns for t in tiled] == [10**12 + i * 5_000_000 for i in range(10, 120)]  # frame i of both patches
