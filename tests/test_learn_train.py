"""Training loop: learns, resumes to the same result, is deterministic, stops early, writes
its run directory, and refuses datasets it cannot train on."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from tactoflow.errors import TactoflowError
from tactoflow.learn.checkpoint import load_checkpoint
from tactoflow.learn.models import grid_node_positions
from tactoflow.learn.train import TrainConfig, split_by_sequence, time_input, train

DIMS = (3, 3, 3)
GAT_SMALL = {"feat_dim": 16, "hidden": 32, "graph_dim": 16, "head_dim": 16}


pytestmark = pytest.mark.usefixtures("torch_one_thread")  # tests/conftest.py


def _dataset(n_seq=4, n_frames=24, seed=0):
    """Frames are a pressure pattern scaled by a per-frame amplitude; the cage deforms in
    proportion (a smooth linear field of node positions), so the mapping is learnable."""
    rng = np.random.default_rng(seed)
    seq = np.repeat(np.arange(n_seq), n_frames)
    times = np.tile(np.arange(n_frames) * 0.005, n_seq)
    amp = np.sin(np.arange(seq.size) * 0.25 + seq)[:, None, None].astype(np.float32)  # [T,1,1]
    pattern = rng.normal(size=(1, 10, 10)).astype(np.float32)
    frames = amp * pattern + 0.01 * rng.normal(size=(seq.size, 10, 10)).astype(np.float32)
    pos = grid_node_positions(*DIMS).numpy()  # [C, 3]
    field = pos @ np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.3], [0.2, 0.0, 1.0]], np.float32)  # [C, 3]
    labels = (amp * field[None] * 2.0).astype(np.float32)  # [T, C, 3] mm
    return frames, labels, seq, times


def _cfg(**kw):
    # one torch thread: bit-for-bit reproducible (two threads may reorder float sums in the backward scatter)
    base = dict(kind="gat", model=GAT_SMALL, epochs=4, batch_size=8, window=4, progress=False, seed=7, threads=1)
    base.update(kw)
    return TrainConfig(**base)


def test_train_overfits_tiny_dataset(tmp_path):
    frames, labels, seq, times = _dataset(n_seq=2, n_frames=24)
    cfg = _cfg(epochs=80, val_fraction=0.0, noise_std=0.0, smooth_lambda=0.0, lr=3e-3, batch_size=8)
    res = train(frames, labels, seq, times, config=cfg, run_dir=tmp_path, cage_dims=DIMS)
    first, last = res.history[0]["train_mse"], min(r["train_mse"] for r in res.history)
    assert last < first / 20, (first, last)


@pytest.mark.parametrize("kind", ["gat", "mlp"])
def test_train_basis_readout_on_independent_frames_fits_and_its_checkpoint_reloads(tmp_path, kind):
    frames, labels, seq, times = _dataset(n_seq=2, n_frames=24)
    model = {**GAT_SMALL, "readout": "basis", "basis": 4} if kind == "gat" else {
        "feat_dim": 16, "hidden": 16, "depth": 3, "readout": "basis", "basis": 4}
    cfg = _cfg(kind=kind, model=model, epochs=60, window=1, val_fraction=0.0, noise_std=0.0,
               smooth_lambda=0.0, lr=3e-3, batch_size=8)
    res = train(frames, labels, seq, times, config=cfg, run_dir=tmp_path, cage_dims=DIMS)
    first, last = res.history[0]["train_mse"], min(r["train_mse"] for r in res.history)
    assert last < first / 20, (first, last)
    m, ck = load_checkpoint(tmp_path / "last")
    assert ck["model"]["readout"] == "basis" and ck["model"]["basis"] == 4
    with torch.inference_mode():
        pred = m.eval()(torch.from_numpy(frames[:4]))
    assert pred.shape == (4, 27, 3)
    # a fitted field, not the mean: the error is a small part of the labels' spread
    err = float((pred.numpy() - labels[:4]).std())
    assert err < 0.2 * float(labels[:4].std()), err


def test_train_resume_equals_uninterrupted(tmp_path):
    data = _dataset()
    cfg = _cfg(epochs=4)
    full = train(*data, config=cfg, run_dir=tmp_path / "full", cage_dims=DIMS)
    train(*data, config=cfg, run_dir=tmp_path / "split", cage_dims=DIMS, max_epochs=2)
    part = load_checkpoint(tmp_path / "split" / "last")[1]["extra"]["state"]
    assert part["epoch"] == 1  # really interrupted after two epochs
    resumed = train(*data, config=cfg, run_dir=tmp_path / "split", cage_dims=DIMS)
    a, _ = load_checkpoint(full.last_checkpoint)
    b, _ = load_checkpoint(resumed.last_checkpoint)
    for (k, va), (_, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        torch.testing.assert_close(va, vb, rtol=0, atol=1e-7, msg=k)
    assert [r["train_loss"] for r in full.history] == pytest.approx([r["train_loss"] for r in resumed.history], abs=1e-7)
    rows = list(csv.DictReader((tmp_path / "split" / "metrics.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2, 3]


def test_train_seed_determinism(tmp_path):
    data = _dataset(n_seq=3, n_frames=16)
    runs = [
        train(*data, config=_cfg(epochs=2, seed=s), run_dir=tmp_path / f"r{i}", cage_dims=DIMS)
        for i, s in enumerate([1, 1, 2])
    ]
    w = [load_checkpoint(r.last_checkpoint)[0].state_dict()["gat2.lin.weight"] for r in runs]
    assert torch.equal(w[0], w[1])
    assert not torch.allclose(w[0], w[2])


def test_train_writes_run_dir_and_best_checkpoint(tmp_path):
    frames, labels, seq, times = _dataset(n_seq=3, n_frames=16)
    cfg = _cfg(kind="mlp", model={"feat_dim": 16, "hidden": 32}, epochs=3, time_mode="phase", phase_period_s=0.04)
    res = train(frames, labels, seq, times, config=cfg, run_dir=tmp_path, cage_dims=DIMS)
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert len(rows) == 3 and float(rows[0]["lr"]) == pytest.approx(1e-3)
    assert float(rows[2]["lr"]) < float(rows[1]["lr"]) < 1e-3  # cosine decay
    assert all(np.isfinite(float(r["val_rmse_mm"])) for r in rows)
    assert (tmp_path / "loss_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    model, config = load_checkpoint(res.best_checkpoint, cage_dims=DIMS, sensor_hw=(10, 10), kind="mlp")
    assert config["time_mode"] == "phase"
    # the model carries the training-set normalisation
    torch.testing.assert_close(model.frame_mean, torch.from_numpy(frames[np.isin(seq, split_by_sequence(seq, 0.2, 7)[0])].mean(0)))


def test_train_direct_regressor(tmp_path):
    frames, _, seq, times = _dataset(n_seq=3, n_frames=12)
    pts = np.random.default_rng(1).uniform(0, 30, size=(40, 3)).astype(np.float32)
    labels = frames.mean(axis=(1, 2))[:, None, None] * pts[None] * 0.1
    cfg = _cfg(kind="direct", model={"feat_dim": 16, "hidden": 16}, epochs=2)
    res = train(frames, labels, seq, times, config=cfg, run_dir=tmp_path, points=pts)
    model, _ = load_checkpoint(res.best_checkpoint, kind="direct")
    assert model(torch.from_numpy(frames[:2])).shape == (2, 40, 3)


def test_train_early_stopping(tmp_path):
    data = _dataset(n_seq=3, n_frames=12)
    cfg = _cfg(kind="mlp", model={"feat_dim": 8, "hidden": 16}, epochs=20, patience=2, min_delta=1e9)
    res = train(*data, config=cfg, run_dir=tmp_path, cage_dims=DIMS)
    assert res.stopped_early and len(res.history) == 3 and res.best_epoch == 0
    again = train(*data, config=cfg, run_dir=tmp_path, cage_dims=DIMS)  # resuming a stopped run
    assert len(again.history) == 3


def test_train_smoothness_term_penalises_jitter(tmp_path):
    from tactoflow.learn.train import _loss

    pred = torch.zeros(3, 5, 3)
    pred[1] += 1.0
    gt = torch.zeros(3, 5, 3)
    total, mse, smooth = _loss(pred, gt, torch.tensor([-1, 0, 1]), 1.0, 0.5)
    assert smooth.item() == pytest.approx(3.0)  # both pairs jump by |(1,1,1)|^2 = 3
    assert mse.item() == pytest.approx(1.0) and total.item() == pytest.approx(2.5)
    _, _, none = _loss(pred, gt, torch.tensor([-1, -1, -1]), 1.0, 0.5)  # no pairs across sequences
    assert none.item() == 0.0


@pytest.mark.parametrize(
    "case,match",
    [
        ("no-labels", "no ground truth"),
        ("one-sequence", ">= 2 sequences"),
        ("nan-labels", "non-finite"),
        ("wrong-cage", "cage_dims"),
        ("other-config", "another training config"),
    ],
    ids=lambda s: s,
)
def test_train_rejects_bad_datasets(tmp_path, case, match):
    frames, labels, seq, times = _dataset(n_seq=2, n_frames=8)
    cfg, dims = _cfg(epochs=1, kind="mlp", model={"feat_dim": 8, "hidden": 8}), DIMS
    if case == "no-labels":
        labels = labels[:, :0]
    elif case == "one-sequence":
        seq = np.zeros_like(seq)
    elif case == "nan-labels":
        labels[3, 2, 1] = np.nan
    elif case == "wrong-cage":
        dims = (4, 4, 4)
    elif case == "other-config":
        train(frames, labels, seq, times, config=cfg, run_dir=tmp_path, cage_dims=dims)
        cfg = _cfg(epochs=1, kind="mlp", model={"feat_dim": 8, "hidden": 8}, lr=0.5)
    with pytest.raises(TactoflowError, match=match):
        train(frames, labels, seq, times, config=cfg, run_dir=tmp_path, cage_dims=dims)


def test_train_config_validation():
    with pytest.raises(TactoflowError, match="phase_period_s"):
        TrainConfig(time_mode="phase")
    with pytest.raises(TactoflowError, match="kind"):
        TrainConfig(kind="cnn")
    with pytest.raises(TactoflowError, match="epochs"):
        TrainConfig(epochs=0)


def test_time_input_modes():
    seq = np.array([0, 0, 0, 1, 1])
    times = np.array([10.0, 10.5, 11.0, 3.0, 3.3])
    np.testing.assert_allclose(time_input(times, seq, "normalised"), [0, 0.5, 1, 0, 1], atol=1e-6)
    np.testing.assert_allclose(time_input(times, seq, "phase", 0.4), [0, 0.25, 0.5, 0, 0.75], atol=1e-5)
    assert not time_input(times, seq, "off").any()


def test_train_frames_per_epoch_val_subset_and_explicit_val_split(tmp_path):
    """frames_per_epoch caps each epoch's draws, val_frames fixes a validation subset, and
    val_sequences replaces the seeded split; the fast GAT path trains like the PyG one."""
    from tactoflow.learn.train import _epoch_batches, _runs, _subsample_runs

    frames, labels, seq, times = _dataset(n_seq=4, n_frames=24)
    runs = _runs(np.arange(48), seq[:48])
    drawn = sum(len(i) for i, _ in _epoch_batches(runs, 4, 8, torch.Generator().manual_seed(0), max_frames=12))
    assert 12 <= drawn <= 15  # whole windows, stopping at the first that reaches 12
    sub = _subsample_runs(runs, 4, 8, seed=0)
    assert sum(r.size for r in sub) == 8 and all(np.all(np.diff(r) == 1) for r in sub)
    seen = []
    for path in ("pyg", "fast"):
        cfg = _cfg(epochs=2, frames_per_epoch=16, val_frames=8, gat_path=path)
        res = train(frames, labels, seq, times, config=cfg, run_dir=tmp_path / path, cage_dims=DIMS,
                    val_sequences=np.array([3]), checkpoint_extra={"note": "x"}, on_epoch=seen.append)
        assert len(res.history) == 2 and np.isfinite(res.best_val_loss)
        _, ck = load_checkpoint(res.best_checkpoint)
        assert ck["extra"]["note"] == "x"
    assert len(seen) == 4
    with pytest.raises(TactoflowError, match="gat_path"):
        _cfg(gat_path="cuda")
    with pytest.raises(TactoflowError, match="frames_per_epoch"):
        _cfg(frames_per_epoch=0)


def test_train_compiled_gat_matches_eager_training(tmp_path, recwarn):
    """TrainConfig.compile runs the grid path under torch.compile: same losses as eager, no fallback."""
    frames, labels, seq, times = _dataset(n_seq=2, n_frames=24)
    kw = dict(epochs=2, val_fraction=0.0, noise_std=0.0, gat_path="fast")
    eager = train(frames, labels, seq, times, config=_cfg(**kw), run_dir=tmp_path / "eager", cage_dims=DIMS)
    comp = train(frames, labels, seq, times, config=_cfg(compile=True, **kw), run_dir=tmp_path / "comp",
                 cage_dims=DIMS)
    assert not [w for w in recwarn if "torch.compile failed" in str(w.message)]
    for a, b in zip(eager.history, comp.history):
        assert b["train_loss"] == pytest.approx(a["train_loss"], rel=1e-3)


def test_train_compile_needs_the_gat_grid_path(tmp_path):
    frames, labels, seq, times = _dataset(n_seq=2, n_frames=8)
    with pytest.raises(TactoflowError, match="compile needs kind: gat with gat_path: fast"):
        train(frames, labels, seq, times, config=_cfg(compile=True), run_dir=tmp_path, cage_dims=DIMS)
    with pytest.raises(TactoflowError, match="compile"):
        TrainConfig(compile="yes")
    basis = {**GAT_SMALL, "readout": "basis", "basis": 4}
    with pytest.raises(TactoflowError, match="readout: basis does not use"):
        train(frames, labels, seq, times, config=_cfg(compile=True, gat_path="fast", model=basis),
              run_dir=tmp_path / "basis", cage_dims=DIMS)


def test_train_compile_failure_falls_back_to_eager_with_a_warning(tmp_path, monkeypatch):
    """No C++ compiler (or any inductor failure): training warns once and goes on eagerly."""
    def broken_compile(fn, **kw):
        def run(*a, **k):
            raise RuntimeError("InductorError: no working C++ compiler found\ndetails")
        return run

    monkeypatch.setattr(torch, "compile", broken_compile)
    frames, labels, seq, times = _dataset(n_seq=2, n_frames=24)
    kw = dict(epochs=2, val_fraction=0.0, noise_std=0.0, gat_path="fast")
    with pytest.warns(UserWarning, match="torch.compile failed .*no working C\\+\\+ compiler"):
        comp = train(frames, labels, seq, times, config=_cfg(compile=True, **kw), run_dir=tmp_path / "c",
                     cage_dims=DIMS)
    eager = train(frames, labels, seq, times, config=_cfg(**kw), run_dir=tmp_path / "e", cage_dims=DIMS)
    assert [r["train_loss"] for r in comp.history] == pytest.approx([r["train_loss"] for r in eager.history])


def _axis_dataset(n_seq=4, n_frames=24):
    """One frame pattern for every sequence, but the labels turn with each sequence's body axis
    (0 or 90 deg): a field only the axis input can tell apart, as a bend about one patch diagonal
    reads like one about the other."""
    frames, _, seq, times = _dataset(n_seq=n_seq, n_frames=n_frames)
    amp = frames.mean(axis=(1, 2)) / np.abs(frames.mean(axis=(1, 2))).max()  # [T], the shared amplitude
    axis = np.where(seq % 2 == 0, 0.0, 90.0).astype(np.float32)
    pos = grid_node_positions(*DIMS).numpy()
    f0, f1 = pos[:, [2, 2, 2]] * [0.2, 0.2, 1.0], pos[:, [0, 1, 0]] * [1.0, -1.0, 0.0]  # [C, 3] each
    c2 = np.cos(np.radians(2 * axis))[:, None, None]
    labels = (2.0 * amp[:, None, None] * (f0[None] + c2 * f1[None])).astype(np.float32)
    return frames, labels, seq, times, axis


def test_train_axis_input_fits_what_the_frames_alone_cannot(tmp_path):
    frames, labels, seq, times, axis = _axis_dataset()
    kw = dict(kind="mlp", epochs=60, window=1, val_fraction=0.0, noise_std=0.0, smooth_lambda=0.0, lr=3e-3)
    model = {"feat_dim": 16, "hidden": 32, "depth": 2, "readout": "basis", "basis": 4}  # the shipped readout
    blind = train(frames, labels, seq, times, run_dir=tmp_path / "blind", cage_dims=DIMS,
                  config=_cfg(model=model, **kw))
    withaxis = train(frames, labels, seq, times, run_dir=tmp_path / "axis", cage_dims=DIMS, body_axis_deg=axis,
                     config=_cfg(model={**model, "axis_input": True}, **kw))
    mse_blind = min(r["train_mse"] for r in blind.history)
    mse_axis = min(r["train_mse"] for r in withaxis.history)
    assert mse_axis < mse_blind / 20, (mse_blind, mse_axis)
    m, ck = load_checkpoint(tmp_path / "axis" / "last")
    assert ck["model"]["axis_input"] is True
    with torch.inference_mode():  # the reloaded model answers each axis with its own field
        x = torch.from_numpy(frames[[0, 24]])
        pred = m.eval()(x, None, torch.from_numpy(axis[[0, 24]]))
    err = float(np.abs(pred.numpy() - labels[[0, 24]]).max())
    assert err < 0.25 * float(np.abs(labels[[0, 24]]).max()), err


@pytest.mark.parametrize("bad", ["missing", "nan", "short"])
def test_train_axis_input_needs_one_finite_axis_per_frame(tmp_path, bad):
    frames, labels, seq, times, axis = _axis_dataset(n_seq=2, n_frames=8)
    given = {"missing": None, "nan": np.where(np.arange(len(axis)) == 3, np.nan, axis), "short": axis[:-1]}[bad]
    cfg = _cfg(epochs=1, kind="mlp", model={"feat_dim": 8, "hidden": 8, "axis_input": True})
    with pytest.raises(TactoflowError, match="axis_input|body_axis_deg"):
        train(frames, labels, seq, times, config=cfg, run_dir=tmp_path, cage_dims=DIMS, body_axis_deg=given)
