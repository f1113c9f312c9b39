"""`tactoflow train CONFIG --out RUN_DIR` on a tiny simulated dataset: the run directory,
resuming, the checkpoint a deformer stage loads, and bad input (no ground truth, bad config,
corrupt run)."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import textwrap
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from tactoflow.cli import main
from tactoflow.messages import RawFrame, TactileFrame
from tactoflow.recording import Recorder


def cli(*args: str, check: bool = False, timeout: float | None = None) -> SimpleNamespace:
    """`tactoflow ARGS` in this process (the CLI's own main(), exit code and both streams):
    a subprocess per call would spend most of this file's time importing torch."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(args))
    res = SimpleNamespace(returncode=rc, stdout=out.getvalue(), stderr=err.getvalue())
    if check and rc != 0:
        raise AssertionError(f"tactoflow {' '.join(args)} exited {rc}:\n{res.stdout}\n{res.stderr}")
    return res

CONFIG = """\
datasets:
  train: [{train}]
  val: [{val}]
preprocess:
  - {{plugin: calibrate, params: {{r_ref_ohm: 10000}}}}
  - {{plugin: median, params: {{size: 3}}}}
cage: {{footprint_mm: [30, 30], margin: 1.2, depth_mm: 5, outward_mm: 5, resolution: 4}}
labels: {{method: idw, k: 8}}
model: {{kind: {kind}, time_mode: "off", feat_dim: 8, hidden: {hidden}}}
train: {{epochs: 3, batch_size: 8, window: 4, patience: 5, seed: 0, threads: 1}}
"""


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("data") / "fabric"
    cli("sim", "fabric", "--motion", "bend", "--points", "300", "--key-poses", "3", "--between", "2",
        "--mechanics", "closed_form", "--out", f"{out}/", check=True, timeout=120)
    files = sorted(out.glob("*.mcap"))
    from tactoflow.sim.catalogue import TRAIN_ORIENTATIONS_DEG

    assert len(files) == len(TRAIN_ORIENTATIONS_DEG) == 18
    val = out.parent / "val"
    val.mkdir()
    files[-1].rename(val / files[-1].name)
    return out


def _config(tmp_path, dataset, kind="gat", hidden=8) -> Path:
    p = tmp_path / f"{kind}.yaml"
    p.write_text(CONFIG.format(train=dataset, val=dataset.parent / "val", kind=kind, hidden=hidden))
    return p


def _rows(run: Path) -> list[dict]:
    with (run / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def test_train_cli_writes_the_run_dir_and_resumes(tmp_path, dataset):
    cfg, run = _config(tmp_path, dataset), tmp_path / "run"
    first = cli("train", str(cfg), "--out", str(run), "--max-epochs", "2", "--no-progress", check=True)
    assert "best epoch" in first.stdout
    assert [r["epoch"] for r in _rows(run)] == ["0", "1"]
    for name in ("best.safetensors", "best.json", "last.safetensors", "last.json", "metrics.csv", "metrics.rrd",
                 "loss_curve.png", "cage.json", "config.yaml"):
        assert (run / name).is_file(), name
    assert (run / "loss_curve.png").read_bytes()[:4] == b"\x89PNG"
    cli("train", str(cfg), "--out", str(run), "--no-progress", check=True)  # resumes at epoch 2
    rows = _rows(run)
    assert [r["epoch"] for r in rows] == ["0", "1", "2"]
    assert all(np.isfinite(float(r["val_loss"])) for r in rows)
    best = json.loads((run / "best.json").read_text())
    assert best["cage_dims"] == [4, 4, 4] and best["extra"]["cage"]["resolution"] == [4, 4, 4]
    assert best["extra"]["preprocess"][0]["plugin"] == "calibrate"

    # the checkpoint drives the deformer stage with no other file
    from tactoflow.testing import run_stage

    frame = TactileFrame(patch_id=0, time_ns=0, values=np.zeros((10, 10), np.float32))
    out = run_stage("deformer_gat", {"checkpoint": str(run / "best")}, inputs=[("tactile", frame)])
    assert out["cage"][0].displacement.shape == (64, 3)


def test_train_cli_direct_and_mlp_kinds(tmp_path, dataset):
    for kind in ("mlp", "direct"):
        run = tmp_path / kind
        proc = cli("train", str(_config(tmp_path, dataset, kind)), "--out", str(run), "--epochs", "1", "--no-progress",
                   check=True)
        assert "Gaussians" in proc.stdout if kind == "direct" else "cage nodes" in proc.stdout
        cfg = json.loads((run / "best.json").read_text())
        assert cfg["kind"] == kind
    assert json.loads((tmp_path / "direct" / "best.json").read_text())["n_points"] == 300


def test_train_cli_dataset_without_ground_truth_is_refused(tmp_path, dataset):
    plain = tmp_path / "plain.mcap"
    rec = Recorder(plain)
    rec.add_topic("raw", RawFrame)
    for i in range(5):
        rec.write("raw", RawFrame(patch_id=0, seq=i, device_time_us=i, host_time_ns=i,
                                  adc=np.full((10, 10), 2000, np.uint16)).encode(), i)
    rec.close()
    cfg = tmp_path / "plain.yaml"
    cfg.write_text(CONFIG.format(train=plain, val=plain, kind="gat", hidden=8))
    proc = cli("train", str(cfg), "--out", str(tmp_path / "run"))
    assert proc.returncode == 2
    assert "no ground truth" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("text, match", [
    ("datasets: {train: [x]}\nmodle: {}\n", "unknown section 'modle'"),
    ("datasets: {train: [x]}\ntrain: {epoch: 3}\n", "train.epoch is not a known key"),
    ("datasets: {}\n", "datasets.train is missing"),
    ("datasets: {train: [no/such/dir/]}\n", "dataset not found"),
    ("datasets: {train: [x]}\npreprocess: [{plugin: median}]\n", "first stage must be calibrate"),
    ("datasets: {train: [x], rest_frames: 'yes'}\n", "datasets.rest_frames must be true or false"),
], ids=["unknown-section", "unknown-train-key", "no-train-data", "missing-dataset", "no-calibrate", "rest-not-bool"])
def test_train_cli_bad_config_is_one_clear_line(tmp_path, text, match):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(textwrap.dedent(text))
    proc = cli("train", str(cfg), "--out", str(tmp_path / "run"))
    assert proc.returncode == 2, proc.stderr
    assert match in proc.stderr and "Traceback" not in proc.stderr


def test_train_cli_corrupt_run_dir_is_a_clear_error(tmp_path, dataset):
    cfg, run = _config(tmp_path, dataset), tmp_path / "run"
    cli("train", str(cfg), "--out", str(run), "--max-epochs", "1", "--no-progress", check=True)
    data = (run / "last.safetensors").read_bytes()
    (run / "last.safetensors").write_bytes(data[: len(data) // 3])
    proc = cli("train", str(cfg), "--out", str(run), "--no-progress")
    assert proc.returncode == 2
    assert "last.safetensors" in proc.stderr and "corrupt" in proc.stderr


def test_rest_frames_join_training_as_zero_displacement_sequences(tmp_path, dataset):
    """datasets.rest_frames: each training file's calib/rest frames, through the same chain, with
    zero labels and their own sequence ids; validation files stay as they are."""
    from tactoflow.commands.train import load_train_config, prepare

    cfg_path = _config(tmp_path, dataset)
    base = load_train_config(cfg_path)
    cfg_path.write_text(cfg_path.read_text().replace("  val: [", "  rest_frames: true\n  val: ["))
    cfg = load_train_config(cfg_path)
    assert cfg["datasets"]["rest_frames"] is True and base["datasets"]["rest_frames"] is False
    quiet = lambda *a, **k: None  # noqa: E731
    x0, y0, s0, t0, v0, *_ = prepare(base, "gat", log=quiet)
    x1, y1, s1, t1, v1, *_, info = prepare(cfg, "gat", log=quiet)
    n_train = len(sorted(dataset.glob("*.mcap")))
    extra = len(x1) - len(x0)
    assert extra == 40 * n_train  # 40 rest frames per training file, none for the val file
    rest = ~np.isin(s1, np.unique(s0))
    assert rest.sum() == extra and len(np.unique(s1[rest])) == n_train
    assert np.all(y1[rest] == 0) and np.all(t1[rest] == 0)
    # the flat patch reads ~0 after calibration, well below what the motion frames read
    assert np.abs(x1[rest]).mean() < 0.2 * np.abs(x0).mean()
    np.testing.assert_array_equal(v1, v0)
    assert info["sequence_duration_s"] == pytest.approx(prepare(base, "gat", log=quiet)[-1]["sequence_duration_s"])


def test_curved_mount_rereadings_share_their_sequence_labels_fitted_once(tmp_path, dataset, monkeypatch):
    """`tactoflow sim --mounts`: the same motion read by a curved patch has the flat sequence's
    ground truth, so prepare fits its labels once; another motion gets its own fit."""
    import tactoflow.commands.train as tr

    out = tmp_path / "mounted"
    cli("sim", "fabric", "--motion", "bend", "--orientation", "30", "--points", "300", "--key-poses", "3",
        "--between", "2", "--mechanics", "closed_form", "--mounts", "1", "--out", f"{out}/", check=True, timeout=120)
    files = sorted(out.glob("*.mcap"))
    assert [f.name for f in files] == ["fabric_bend_orient030.mcap", "fabric_bend_orient030_mount0.mcap"]
    other = sorted(dataset.glob("*.mcap"))[0]
    cfg_path = _config(tmp_path, dataset)
    cfg = tr.load_train_config(cfg_path)
    cfg["datasets"]["train"] = [str(f) for f in files] + [str(other)]
    calls = []
    real = tr.cage_labels
    monkeypatch.setattr(tr, "cage_labels", lambda *a, **k: calls.append(a[0].name) or real(*a, **k))
    x, y, s, *_ = tr.prepare(cfg, "gat", log=lambda *a, **k: None)
    assert calls == ["fabric/bend/orient030", "fabric/bend/orient000", "fabric/bend/orient170"]  # + the val file
    flat, mount = (s == 0), (s == 1)
    np.testing.assert_array_equal(y[flat], y[mount])
    assert not np.allclose(x[flat], x[mount], atol=1e-3)  # the curved patch reads the same motion otherwise


def test_narrow_body_augmentation_marks_the_rig_bends_and_trains_from_the_config(tmp_path, dataset):
    """train.narrow_body (docs/training.md, "Narrow bodies"): prepare hands the training loop each
    training frame's bend direction (the file's clamp orientation; NaN for validation frames) and
    the taxel layout; the config keys reach the checkpoint, and a bad range is one clear line."""
    from tactoflow.commands.train import load_train_config, prepare

    cfg_path = _config(tmp_path, dataset)
    x, y, s, t, v, cage, pts, info = prepare(load_train_config(cfg_path), "gat", log=lambda *a, **k: None)
    spans = info["bend_span_deg"]
    assert spans.shape == (len(x),)
    train_files = sorted(dataset.glob("*.mcap"))
    for sid, f in enumerate(train_files):
        assert np.all(spans[s == sid] == float(f.stem.split("orient")[1]))
    assert np.all(np.isnan(spans[np.isin(s, v)]))  # the validation file (170 deg) is never augmented
    uv = info["taxel_uv"]
    assert uv.shape == (10, 10, 2)
    np.testing.assert_allclose(uv[0, :, 0], (np.arange(10) - 4.5) * 3.0)  # u along a row, 3 mm pitch
    np.testing.assert_allclose(uv[:, 0, 1], (np.arange(10) - 4.5) * 3.0)  # v down a column

    on = tmp_path / "on.yaml"
    on.write_text(cfg_path.read_text().replace(
        "threads: 1}", "threads: 1, narrow_body: 0.5, narrow_body_width_mm: [16, 24], narrow_body_side: [0.4, 0.7]}"))
    run = tmp_path / "run"
    cli("train", str(on), "--out", str(run), "--epochs", "1", "--no-progress", check=True)
    saved = json.loads((run / "last.json").read_text())["extra"]["train_config"]
    got = (saved["narrow_body"], saved["narrow_body_width_mm"], saved["narrow_body_side"])
    assert got == (0.5, [16.0, 24.0], [0.4, 0.7])
    bad = tmp_path / "bad.yaml"
    bad.write_text(cfg_path.read_text().replace("threads: 1}", "threads: 1, narrow_body_side: [0.7, 0.4]}"))
    proc = cli("train", str(bad), "--out", str(tmp_path / "bad"))
    assert proc.returncode == 2 and "narrow_body_side" in proc.stderr and "Traceback" not in proc.stderr


def test_axis_input_trains_on_the_rig_clamp_orientation_and_reads_a_robot_axis(tmp_path, dataset):
    """model.axis_input (docs/training.md, "The body axis as an input"): every frame's axis is its
    file's clamp orientation, folded into (-90, 90]; a robot's is its long axis in the patch frame,
    minus the angle the patch was turned by."""
    from tactoflow.commands.train import load_train_config, prepare
    from tactoflow.sim.dataset import body_axis_deg, load_dataset

    cfg_path = _config(tmp_path, dataset)
    x, y, s, t, v, cage, pts, info = prepare(load_train_config(cfg_path), "gat", log=lambda *a, **k: None)
    axes = info["body_axis_deg"]
    files = sorted(dataset.glob("*.mcap")) + sorted((dataset.parent / "val").glob("*.mcap"))
    for sid, f in enumerate(files):
        o = float(f.stem.split("orient")[1])
        assert np.all(axes[s == sid] == (o if o <= 90 else o - 180)), f.name
    on = tmp_path / "on.yaml"
    on.write_text(cfg_path.read_text().replace("hidden: 8}", "hidden: 8, axis_input: true}"))
    run = tmp_path / "run"
    cli("train", str(on), "--out", str(run), "--epochs", "1", "--no-progress", check=True)
    assert json.loads((run / "best.json").read_text())["model"]["axis_input"] is True

    robot = tmp_path / "robot.mcap"
    cli("sim", "pneunet-bend", "--points", "300", "--key-poses", "2", "--between", "0", "--patch-angle", "30",
        "--out", str(robot), check=True)
    assert body_axis_deg(load_dataset(robot)) == pytest.approx(-30.0, abs=0.5)


def test_a_dataset_entry_may_carry_its_own_label_settings(tmp_path, dataset):
    """datasets.train entries {path, labels}: that entry's files get its label settings over the
    config's (the beam rig's round bodies with extension: fit, docs/training.md, "A beam rig"),
    the other files keep the config's; the run's config.yaml loads again; bad keys are one line."""
    import yaml

    import tactoflow.commands.train as tr

    files = sorted(dataset.glob("*.mcap"))
    cfg_path = _config(tmp_path, dataset)
    text = cfg_path.read_text().replace(f"  train: [{dataset}]", f"  train: [{files[0]}, {{path: {files[1]}, labels: {{k: 4}}}}]")
    mixed = tmp_path / "mixed.yaml"
    mixed.write_text(text)
    cfg = tr.load_train_config(mixed)
    assert cfg["datasets"]["train"] == [str(files[0]), {"path": str(files[1]), "labels": {"k": 4}}]
    quiet = lambda *a, **k: None  # noqa: E731
    _, y, s, *_ = tr.prepare(cfg, "gat", log=quiet)
    base = tr.load_train_config(cfg_path)
    base["datasets"]["train"] = [str(files[0]), str(files[1])]
    _, y0, s0, *_ = tr.prepare(base, "gat", log=quiet)
    np.testing.assert_array_equal(s, s0)
    np.testing.assert_array_equal(y[s == 0], y0[s0 == 0])  # the plain entry: the config's labels
    assert not np.allclose(y[s == 1], y0[s0 == 1], atol=1e-4)  # its own k
    seq = __import__("tactoflow.sim.dataset", fromlist=["load_dataset"]).load_dataset(files[1])
    want, _ = tr.cage_labels(seq, tr.sequence_cage(seq, cfg["cage"]), {**cfg["labels"], "k": 4})
    np.testing.assert_allclose(y[s == 1], want, atol=1e-6)
    # what `tactoflow train` writes into RUN_DIR/config.yaml reads back the same
    again = tmp_path / "again.yaml"
    again.write_text(yaml.safe_dump(cfg, sort_keys=False))
    assert tr.load_train_config(again)["datasets"] == cfg["datasets"]
    for entry, needle in (("{path: x/, labels: {kk: 1}}", "labels.kk is not a known key"),
                          ("{path: x/, extension: fit}", "give a path, or {path: DIR/, labels: {KEY: VALUE}}")):
        bad = tmp_path / "bad.yaml"
        bad.write_text(text.replace(f"{{path: {files[1]}, labels: {{k: 4}}}}", entry))
        proc = cli("train", str(bad), "--out", str(tmp_path / "b"))
        assert proc.returncode == 2 and needle in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
