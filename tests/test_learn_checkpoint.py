"""Checkpoints: safetensors + JSON round trip, and every bad checkpoint a user can meet."""

from __future__ import annotations

import json
import pickle

import pytest
import torch

from tactoflow.errors import TactoflowError
from tactoflow.learn.checkpoint import checkpoint_paths, load_checkpoint, read_config, save_checkpoint
from tactoflow.learn.models import DirectRegressor, GATCageDeformer, MLPCageDeformer


pytestmark = pytest.mark.usefixtures("torch_one_thread")  # tests/conftest.py


def _models():
    torch.manual_seed(0)
    return {
        "gat": GATCageDeformer(cage_dims=(3, 4, 2), time_mode="phase", feat_dim=16, hidden=32, graph_dim=16, head_dim=8),
        "mlp": MLPCageDeformer(cage_dims=(3, 3, 3), sensor_hw=(10, 20), feat_dim=16, hidden=32),
        "direct": DirectRegressor(points=torch.rand(50, 3) * 40, time_mode="normalised", feat_dim=16, hidden=16),
    }


@pytest.fixture
def gat_ckpt(tmp_path):
    m = GATCageDeformer(cage_dims=(3, 3, 3), feat_dim=16, hidden=32, graph_dim=16, head_dim=8)
    m.set_normalisation(torch.full((10, 10), 0.5), torch.full((10, 10), 2.0), 3.5)
    w, c = save_checkpoint(tmp_path / "model", m)
    return m, w, c


@pytest.mark.parametrize("kind", ["gat", "mlp", "direct"], ids=lambda s: s)
def test_checkpoint_round_trip(tmp_path, kind):
    m = _models()[kind]
    hw = m.sensor_hw
    m.set_normalisation(torch.rand(hw), torch.rand(hw) + 0.5, 4.25)
    w, c = save_checkpoint(tmp_path / "ck", m, extra={"note": "x"})
    assert w.read_bytes()[8:9] == b"{"  # safetensors: u64 header length, then JSON header
    frames, t = torch.randn(2, *hw), torch.rand(2)
    with torch.no_grad():
        expected = m.eval()(frames, t)
    for path in (w, c, tmp_path / "ck"):  # weights, config or stem all open it
        loaded, config = load_checkpoint(path)
        assert config["kind"] == kind and config["extra"] == {"note": "x"}
        assert config["time_mode"] == m.time_mode and tuple(config["sensor_hw"]) == hw
        assert loaded.disp_scale_mm == 4.25
        with torch.no_grad():
            torch.testing.assert_close(loaded(frames, t), expected, rtol=0, atol=0)


def test_checkpoint_config_is_plain_json(gat_ckpt):
    _, _, c = gat_ckpt
    config = json.loads(c.read_text())
    assert config["cage_dims"] == [3, 3, 3] and config["sensor_hw"] == [10, 10]
    assert config["normalisation"]["disp_scale_mm"] == 3.5
    assert config["normalisation"]["frame_std"][0][0] == 2.0
    assert config["version"] == 1 and config["model"]["heads"] == 4


def test_checkpoint_wrong_cage_names_both_shapes(gat_ckpt):
    _, w, _ = gat_ckpt
    with pytest.raises(TactoflowError, match=r"3x3x3 cage.*15x15x15 cage"):
        load_checkpoint(w, cage_dims=(15, 15, 15))


def test_checkpoint_wrong_sensor_grid_names_both_shapes(gat_ckpt):
    _, w, _ = gat_ckpt
    with pytest.raises(TactoflowError, match=r"10x10 sensor grid.*20x10"):
        load_checkpoint(w, sensor_hw=(20, 10))


def test_checkpoint_wrong_kind(gat_ckpt):
    _, w, _ = gat_ckpt
    with pytest.raises(TactoflowError, match="'gat' model.*'mlp'"):
        load_checkpoint(w, kind="mlp")


def test_checkpoint_matching_expectations_load(gat_ckpt):
    _, w, _ = gat_ckpt
    load_checkpoint(w, cage_dims=(3, 3, 3), sensor_hw=(10, 10), kind="gat")


def test_checkpoint_truncated_weights(gat_ckpt):
    _, w, _ = gat_ckpt
    data = w.read_bytes()
    w.write_bytes(data[: len(data) // 2])
    with pytest.raises(TactoflowError, match="truncated, corrupt"):
        load_checkpoint(w)


def test_checkpoint_flipped_byte(gat_ckpt):
    _, w, _ = gat_ckpt
    data = bytearray(w.read_bytes())
    data[-10] ^= 0xFF
    w.write_bytes(bytes(data))
    with pytest.raises(TactoflowError, match="SHA-256"):
        load_checkpoint(w)


def _fix_sha(w, c):
    from tactoflow.learn.checkpoint import _sha256

    config = json.loads(c.read_text())
    config["weights_sha256"] = _sha256(w)
    c.write_text(json.dumps(config))


def test_checkpoint_garbage_weights_with_matching_hash(gat_ckpt):
    _, w, c = gat_ckpt
    w.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00not json at all!" + b"\x00" * 32)
    _fix_sha(w, c)
    with pytest.raises(TactoflowError, match="corrupt"):
        load_checkpoint(w)


def test_checkpoint_pickle_is_never_executed(gat_ckpt, tmp_path):
    _, w, c = gat_ckpt
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (marker.write_text, ("executed",))

    w.write_bytes(pickle.dumps(Evil()))
    _fix_sha(w, c)
    with pytest.raises(TactoflowError, match="corrupt"):
        load_checkpoint(w)
    assert not marker.exists()


def test_checkpoint_weights_for_another_model(tmp_path):
    small = GATCageDeformer(cage_dims=(3, 3, 3), feat_dim=16, hidden=32, graph_dim=16, head_dim=8)
    other = GATCageDeformer(cage_dims=(3, 3, 3), feat_dim=16, hidden=64, graph_dim=16, head_dim=8)
    w, c = save_checkpoint(tmp_path / "a", small)
    w2, _ = save_checkpoint(tmp_path / "b", other)
    w.write_bytes(w2.read_bytes())
    _fix_sha(w, c)
    with pytest.raises(TactoflowError, match="do not fit a gat model"):
        load_checkpoint(w)


@pytest.mark.parametrize(
    "edit,match",
    [
        (lambda s: s[: len(s) // 2], "config .* is corrupt"),
        (lambda s: s.replace('"version": 1', '"version": 99'), "format version 99"),
        (lambda s: s.replace('"tactoflow-deformer"', '"something-else"'), "not a tactoflow deformer"),
        (lambda s: s.replace('"kind": "gat"', '"kind": "transformer"'), "unknown model kind"),
        (lambda s: s.replace('"heads": 4', '"heads": "four"'), "invalid config|not divisible"),
    ],
    ids=["truncated-json", "future-version", "foreign-json", "unknown-kind", "bad-hparam"],
)
def test_checkpoint_bad_config(gat_ckpt, edit, match):
    _, w, c = gat_ckpt
    c.write_text(edit(c.read_text()))
    with pytest.raises(TactoflowError, match=match):
        load_checkpoint(w)


def test_checkpoint_missing_files(gat_ckpt, tmp_path):
    _, w, c = gat_ckpt
    with pytest.raises(TactoflowError, match="not found"):
        load_checkpoint(tmp_path / "nope.safetensors")
    w.unlink()
    with pytest.raises(TactoflowError, match="weights .* not found"):
        load_checkpoint(c)


def test_checkpoint_paths_accept_either_file():
    assert checkpoint_paths("a/b.json") == checkpoint_paths("a/b.safetensors") == checkpoint_paths("a/b")


def test_checkpoint_extra_tensors_round_trip(tmp_path):
    m = _models()["mlp"]
    save_checkpoint(tmp_path / "x", m, tensors={"optim/0/step": torch.tensor([3.0])})
    _, config, extras = load_checkpoint(tmp_path / "x", return_extra_tensors=True)
    assert extras["optim/0/step"].item() == 3.0
    assert read_config(tmp_path / "x")["kind"] == "mlp"
