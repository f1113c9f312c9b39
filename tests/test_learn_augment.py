"""The narrow-body augmentation (tactoflow.learn.augment, TrainConfig.narrow_body): its per-taxel
gains against a hand computation, what the training loop does and does not touch, and its
config errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tactoflow.errors import TactoflowError
from tactoflow.learn.augment import narrow_body_factors
from tactoflow.learn.train import TrainConfig, _narrow_body, train

from tests.test_learn_train import DIMS, _cfg, _dataset

pytestmark = pytest.mark.usefixtures("torch_one_thread")  # tests/conftest.py

PITCH = 3.0
# the patch's 10 x 10 taxel centres (mm): rows along v, columns along u, as the simulator lays them out
_c = (np.arange(10) - 4.5) * PITCH
UV = np.stack(np.meshgrid(_c, _c), -1).astype(np.float32)  # [H, W, 2]: UV[i, j] = (u_j, v_i)


def _factors(span, width, side):
    t = lambda a: torch.tensor([a], dtype=torch.float32)  # noqa: E731
    return narrow_body_factors(torch.from_numpy(UV), t(span), t(width), t(side))[0].numpy()


def test_a_bend_along_u_dims_the_rows_beyond_half_the_width_by_the_side_gain():
    f = _factors(0.0, 20.0, 0.5)
    # hand computation: distance from the span axis (the u axis) is |v|; logistic step 1 mm wide at 10 mm
    v = np.abs(UV[..., 1])
    expect = 1.0 - 0.5 / (1.0 + np.exp(-(v - 10.0)))
    np.testing.assert_allclose(f, expect, rtol=1e-5, atol=1e-6)
    assert f[0, 5] == pytest.approx(0.5 + 0.5 / (1 + np.exp(3.5)), abs=1e-5)  # outer row, |v| 13.5: ~ the side gain
    assert f[4, 5] > 0.999  # central row (|v| 1.5 mm): untouched to 1e-3
    np.testing.assert_allclose(f, f[:, :1].repeat(10, 1))  # the same along a row (along the bend)


def test_the_gain_pattern_turns_with_the_bend_direction():
    np.testing.assert_allclose(_factors(90.0, 20.0, 0.3), _factors(0.0, 20.0, 0.3).T, atol=1e-6)
    d = _factors(45.0, 20.0, 0.3)
    np.testing.assert_allclose(d, d.T, atol=1e-6)  # symmetric about the diagonal it runs along
    assert d[0, 0] > 0.999 and d[0, 9] < 0.31  # the corner on the axis is on the bent face, the other on a side
    np.testing.assert_allclose(_factors(30.0, 20.0, 0.3), _factors(210.0, 20.0, 0.3), atol=1e-6)


def test_sides_that_read_like_the_face_or_a_body_wider_than_the_patch_change_nothing():
    np.testing.assert_allclose(_factors(0.0, 20.0, 1.0), 1.0)
    assert _factors(0.0, 80.0, 0.0).min() > 0.9999


def test_batch_draws_follow_the_window_and_skip_frames_that_are_not_bends():
    cfg = _cfg(narrow_body=1.0, narrow_body_width_mm=(14.0, 26.0), narrow_body_side=(0.2, 0.4))
    x = torch.ones(6, 10, 10)
    span = torch.tensor([0.0, 0.0, 0.0, float("nan"), 90.0, 90.0])
    prev = np.array([-1, 0, 1, -1, -1, 4])  # windows: frames 0-2, 3, 4-5
    out = _narrow_body(x, span, torch.from_numpy(UV), cfg, torch.Generator().manual_seed(0), prev)
    assert torch.equal(x, torch.ones(6, 10, 10))  # the batch it was given is not modified
    assert torch.equal(out[3], x[3])  # not a bend: untouched
    assert torch.equal(out[0], out[1]) and torch.equal(out[1], out[2])  # one body per window
    assert torch.equal(out[4], out[5]) and not torch.allclose(out[4], out[0].T)  # another window, its own draw
    for k in (0, 4):
        edge = out[k][0, 5] if k == 0 else out[k][5, 0]  # a taxel on the side of a bend along u / v
        assert 0.2 - 1e-6 <= edge <= 0.45
    np.testing.assert_allclose(out[4].numpy()[:, 0], out[4].numpy()[:, 0][0])  # bend along v: a column is constant


def test_off_by_default_and_frames_that_are_not_bends_train_exactly_as_without_it(tmp_path):
    frames, labels, seq, times = _dataset(n_seq=3, n_frames=16)
    kw = dict(epochs=3, val_fraction=0.0, noise_std=0.0, window=1)
    assert TrainConfig().narrow_body == 0.0
    plain = train(frames, labels, seq, times, config=_cfg(**kw), run_dir=tmp_path / "a", cage_dims=DIMS)
    no_bends = train(frames, labels, seq, times, config=_cfg(narrow_body=1.0, **kw), run_dir=tmp_path / "b",
                     cage_dims=DIMS, bend_span_deg=np.full(len(frames), np.nan), taxel_uv=UV)
    bends = train(frames, labels, seq, times, config=_cfg(narrow_body=1.0, **kw), run_dir=tmp_path / "c",
                  cage_dims=DIMS, bend_span_deg=np.zeros(len(frames)), taxel_uv=UV)
    losses = lambda r: [h["train_loss"] for h in r.history]  # noqa: E731
    assert losses(no_bends) == losses(plain)
    assert losses(bends) != losses(plain)


def test_a_run_saved_before_the_augmentation_existed_resumes(tmp_path):
    frames, labels, seq, times = _dataset(n_seq=3, n_frames=16)
    cfg = _cfg(epochs=4, val_fraction=0.0)
    train(frames, labels, seq, times, config=cfg, run_dir=tmp_path, cage_dims=DIMS, max_epochs=2)
    meta = tmp_path / "last.json"
    doc = json.loads(meta.read_text())
    for k in ("narrow_body", "narrow_body_width_mm", "narrow_body_side"):
        del doc["extra"]["train_config"][k]
    meta.write_text(json.dumps(doc))
    res = train(frames, labels, seq, times, config=cfg, run_dir=tmp_path, cage_dims=DIMS)
    assert [h["epoch"] for h in res.history] == [0, 1, 2, 3]
    with pytest.raises(TactoflowError, match="another training config"):  # turning it on is another run
        train(frames, labels, seq, times, config=_cfg(epochs=5, val_fraction=0.0, narrow_body=0.5),
              run_dir=tmp_path, cage_dims=DIMS, bend_span_deg=np.zeros(len(frames)), taxel_uv=UV)


@pytest.mark.parametrize("kw, match", [
    ({"narrow_body": 1.5}, r"narrow_body=1.5 must be a share in \[0, 1\]"),
    ({"narrow_body_width_mm": (26.0, 14.0)}, r"narrow_body_width_mm=\(26.0, 14.0\) must be a range"),
    ({"narrow_body_width_mm": (0.0, 14.0)}, "0 < lo <= hi"),
    ({"narrow_body_side": [0.2, 1.5]}, r"0 <= lo <= hi <= 1"),
    ({"narrow_body_side": 0.5}, "must be a range"),
])
def test_bad_settings_are_one_clear_line(kw, match):
    with pytest.raises(TactoflowError, match=match):
        TrainConfig(**kw)


def test_turned_on_without_the_bend_directions_is_a_clear_error(tmp_path):
    frames, labels, seq, times = _dataset(n_seq=2, n_frames=8)
    with pytest.raises(TactoflowError, match="needs bend_span_deg"):
        train(frames, labels, seq, times, config=_cfg(narrow_body=0.5), run_dir=tmp_path, cage_dims=DIMS)
    with pytest.raises(TactoflowError, match="do not match"):
        train(frames, labels, seq, times, config=_cfg(narrow_body=0.5), run_dir=tmp_path, cage_dims=DIMS,
              bend_span_deg=np.zeros(3), taxel_uv=UV)
