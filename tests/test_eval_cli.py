"""`tactoflow eval` on simulated unseen robots: Table I, angle errors, plots, clear errors."""

from __future__ import annotations

import json

import pytest

from .helpers import cli, write

STATIC = """\
name: evalstatic
stages:
  - id: patch
    plugin: sim_patch
    outputs: {raw: raw}
  - id: calib
    plugin: calibrate
    inputs: {raw: raw}
    outputs: {out: calibrated}
  - id: median
    plugin: median
    inputs: {in: calibrated}
    outputs: {out: tactile}
  - id: deformer
    plugin: static
    params: {cage: unused.json}
    inputs: {tactile: tactile}
    outputs: {cage: cage}
  - id: propagate
    plugin: idw
    params: {object: unused.ply, cage: unused.json}
    inputs: {cage: cage}
    outputs: {gaussians: gaussians}
"""


@pytest.fixture(scope="module")
def test_data(tmp_path_factory):
    d = tmp_path_factory.mktemp("evaldata")
    for scene, name in (("pneunet-bend", "pn.mcap"), ("finger-twist", "fi.mcap")):
        proc = cli("sim", scene, "--out", str(d / name), "--points", "1500", "--key-poses", "3", "--between", "2", cwd=d)
        assert proc.returncode == 0, proc.stderr
    return d


def test_eval_static_baseline_writes_table_plots_and_json(tmp_path, test_data):
    pipe = write(tmp_path / "static.yaml", STATIC)
    proc = cli("eval", str(pipe), "--data", str(test_data / "pn.mcap"), "--data", str(test_data / "fi.mcap"),
               "--out", str(tmp_path / "res"), "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert not doc["partial"]
    assert set(doc["by_motion"]) == {"bending", "twisting"}
    bend = doc["by_motion"]["bending"]
    # no deformation predicted: the error grows with the bend and the rest frame is the best one
    per = json.loads((tmp_path / "res" / "results.json").read_text())["per_frame"]
    pn = next(v for k, v in per.items() if "pneunet" in k)
    assert pn["chamfer_mm/full"][-1] > pn["chamfer_mm/full"][0] > 0
    assert 0 < bend["iou/full"]["mean"] < 1
    assert doc["angle_errors"]["bending_err_deg"] > 10
    assert "| Bending (full) |" in doc["table_one_markdown"]
    # per sequence: the means of its own frames, and a row each in results.md
    name = next(k for k in per if "pneunet" in k)
    seq = doc["by_sequence"][name]
    assert seq["motion"] == "bending" and seq["frames"] == len(pn["iou/full"]) and not seq["partial"]
    assert seq["iou/full"] == pytest.approx(sum(pn["iou/full"]) / len(pn["iou/full"]))
    assert seq["bend_err_deg"] == pytest.approx(sum(pn["bend_err_deg"]) / len(pn["bend_err_deg"]))
    md = (tmp_path / "res" / "results.md").read_text()
    assert f"| {name} | bending | {seq['frames']} | {seq['iou/full']:.3f} |" in md
    assert set(doc["by_sequence"]) == set(per)
    for png in ("per_frame_errors.png",):
        assert (tmp_path / "res" / png).stat().st_size > 10_000
    assert list((tmp_path / "res").glob("heatmap_*.png"))


def test_eval_refuses_training_sequences_and_missing_data(tmp_path):
    pipe = write(tmp_path / "static.yaml", STATIC)
    proc = cli("sim", "fabric", "--out", f"{tmp_path / 'fab'}/", "--points", "400", "--key-poses", "2",
               "--between", "1", "--orientation", "0", "--motion", "bend")
    assert proc.returncode == 0, proc.stderr
    files = sorted((tmp_path / "fab").glob("*.mcap"))
    bad = cli("eval", str(pipe), "--data", str(files[0]), "--out", str(tmp_path / "r"))
    assert bad.returncode == 2 and "zero-shot evaluation uses unseen robots" in bad.stderr
    none = cli("eval", str(pipe), "--out", str(tmp_path / "r"))
    assert none.returncode == 2 and "no --data given" in none.stderr
    # the validation robots are unseen by training: eval takes them (they choose between pipelines)
    proc = cli("sim", "robot-val", "--out", f"{tmp_path / 'val'}/", "--points", "400", "--key-poses", "2",
               "--between", "1", "--motion", "twist", "--angles", "0")
    assert proc.returncode == 0, proc.stderr
    (val,) = sorted((tmp_path / "val").glob("*.mcap"))
    ok = cli("eval", str(pipe), "--data", str(val), "--out", str(tmp_path / "rv"), "--json", "--no-plots")
    assert ok.returncode == 0, ok.stderr
    assert json.loads((tmp_path / "rv" / "results.json").read_text())["sequences"][0]["name"] == "robot/fibre_tube_val/twist/angle+00"


def test_eval_two_files_of_one_scene_keep_both_per_frame_results(tmp_path, test_data):
    """The same robot recorded twice (another patch angle): one per-frame entry and heat map each."""
    proc = cli("sim", "finger-twist", "--out", str(tmp_path / "fi45.mcap"), "--points", "1500", "--key-poses", "3",
               "--between", "2", "--patch-angle", "45", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    pipe = write(tmp_path / "static.yaml", STATIC)
    proc = cli("eval", str(pipe), "--data", str(test_data / "fi.mcap"), "--data", str(tmp_path / "fi45.mcap"),
               "--out", str(tmp_path / "res"), "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    names = [s["name"] for s in doc["sequences"]]
    assert names == ["robot/fibre_tube/twist@fi", "robot/fibre_tube/twist@fi45"], names
    per = json.loads((tmp_path / "res" / "results.json").read_text())["per_frame"]
    assert set(per) == set(names)
    assert len(list((tmp_path / "res").glob("heatmap_*.png"))) == 2


def test_eval_binds_an_axis_checkpoint_to_each_sequence_mount(tmp_path, test_data):
    """A checkpoint trained with model.axis_input gets each test sequence's body axis (its patch
    mount, as a live pipeline's params.body_axis_deg would give it); an axis-blind one is left alone."""
    import torch

    from tactoflow.evaluation import _override_params
    from tactoflow.geometry.cage import make_cage
    from tactoflow.learn.checkpoint import save_checkpoint
    from tactoflow.learn.models import MLPCageDeformer
    from tactoflow.pipeline import load_pipeline
    from tactoflow.sim.dataset import body_axis_deg, load_dataset

    cage = make_cage([0, 0, 0], [0, 0, 1], [1, 0, 0], resolution=3)
    for name, axis in (("axis", True), ("blind", False)):
        m = MLPCageDeformer(cage_dims=cage.shape, axis_input=axis, feat_dim=8, hidden=8)
        save_checkpoint(tmp_path / name, m, extra={"cage": cage.to_dict()})
    sets = {}
    for name in ("axis", "blind"):
        text = STATIC.replace("plugin: static\n    params: {cage: unused.json}",
                              f"plugin: deformer_mlp\n    params: {{checkpoint: {tmp_path / name}}}")
        spec = load_pipeline(write(tmp_path / f"{name}.yaml", text))
        sets[name] = _override_params(spec, "o.ply", "c.json", 40, 1e4, body_axis_deg=-45.0)
    assert "deformer.body_axis_deg=-45" in sets["axis"]
    assert not any("body_axis_deg" in s for s in sets["blind"])
    assert body_axis_deg(load_dataset(test_data / "pn.mcap")) == pytest.approx(0.0, abs=0.5)  # rows along the body


def test_eval_axis_binding_end_to_end_and_an_explicit_set_wins(tmp_path, test_data):
    """Through `tactoflow eval` with the shipped axis checkpoint: the bound mount (0 deg on this
    file) gives the same numbers as --set body_axis_deg=0, and a --set wrong axis is honoured."""
    from .helpers import REPO_ROOT

    ck = REPO_ROOT / "checkpoints"
    text = (STATIC.replace("plugin: static\n    params: {cage: unused.json}",
                           f"plugin: deformer_gat\n    params: {{checkpoint: {ck / 'gat_small'}, body_axis_deg: 30}}")
            .replace("params: {object: unused.ply, cage: unused.json}",
                     f"params: {{object: unused.ply, cage: {ck / 'fabric_cage.json'}}}"))
    pipe = write(tmp_path / "gat.yaml", text)

    def run(*extra):
        proc = cli("eval", str(pipe), "--data", str(test_data / "pn.mcap"), "--no-plots", "--json",
                   "--out", str(tmp_path / "out"), *extra)
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout)["average_full"]

    bound = run()  # the pipeline says 30; eval binds the sequence's own 0
    assert bound == run("--set", "deformer.body_axis_deg=0")
    assert bound != run("--set", "deformer.body_axis_deg=90")


def _interrupt_on_call(monkeypatch, k: int, how):
    """Make the k-th (1-based) evaluate_sequence call interrupt the run; earlier ones run for real."""
    import tactoflow.evaluation as ev

    real, calls = ev.evaluate_sequence, []

    def wrapped(*a, **kw):
        calls.append(a[1].name)
        if len(calls) == k:
            how()
        return real(*a, **kw)

    monkeypatch.setattr(ev, "evaluate_sequence", wrapped)
    return calls


def test_eval_sigterm_keeps_what_was_scored_marks_it_partial_and_stops_the_compare(tmp_path, test_data, monkeypatch,
                                                                                      capsys):
    import os
    import signal
    import time

    from tactoflow.cli import main

    def sigterm():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(10)  # the handler raises here; reaching the end would mean SIGTERM was not turned into an interrupt

    def unhandled(signum, frame):  # what runs if the verb did not take SIGTERM over (rather than killing pytest)
        raise AssertionError("tactoflow eval left SIGTERM to the default handler")

    before = signal.signal(signal.SIGTERM, unhandled)
    try:
        calls = _interrupt_on_call(monkeypatch, 2, sigterm)
        a, b = write(tmp_path / "a.yaml", STATIC), write(tmp_path / "b.yaml", STATIC)
        rc = main(["eval", "--compare", str(a), str(b), "--data", str(test_data / "pn.mcap"), "--data",
                   str(test_data / "fi.mcap"), "--out", str(tmp_path / "res"), "--no-plots"])
        assert signal.getsignal(signal.SIGTERM) is unhandled  # the verb restores the handler it found
    finally:
        signal.signal(signal.SIGTERM, before)
    err = capsys.readouterr().err
    assert rc == 1 and len(calls) == 2  # b never started
    assert "interrupted; not evaluated: " + str(b) in err
    doc = json.loads((tmp_path / "res" / "a" / "results.json").read_text())
    assert doc["partial"] and doc["interrupted"]
    assert [s["name"] for s in doc["sequences"]] == [calls[0]] and not doc["sequences"][0]["partial"]
    assert "**PARTIAL RESULTS**" in (tmp_path / "res" / "a" / "results.md").read_text()
    assert not (tmp_path / "res" / "b").exists()
    assert "| a (partial) |" in (tmp_path / "res" / "comparison.md").read_text()


def test_eval_interrupted_before_any_sequence_writes_an_empty_partial_report(tmp_path, test_data, monkeypatch):
    from tactoflow.cli import main

    def ctrl_c():
        raise KeyboardInterrupt

    _interrupt_on_call(monkeypatch, 1, ctrl_c)
    rc = main(["eval", str(write(tmp_path / "s.yaml", STATIC)), "--data", str(test_data / "pn.mcap"),
               "--out", str(tmp_path / "res"), "--no-plots"])
    assert rc == 1
    doc = json.loads((tmp_path / "res" / "results.json").read_text())
    assert doc["partial"] and doc["interrupted"] and doc["sequences"] == []
    md = (tmp_path / "res" / "results.md").read_text()
    assert "**PARTIAL RESULTS**" in md and "Interrupted before any sequence was scored" in md


def test_eval_every_scores_every_nth_frame_with_the_full_runs_values(tmp_path, test_data):
    pipe = write(tmp_path / "static.yaml", STATIC)
    data = ["--data", str(test_data / "pn.mcap")]
    full = cli("eval", str(pipe), *data, "--out", str(tmp_path / "all"), "--no-plots", "--json")
    third = cli("eval", str(pipe), *data, "--out", str(tmp_path / "third"), "--no-plots", "--json", "--every", "3")
    assert full.returncode == 0 and third.returncode == 0, third.stderr
    doc = json.loads(third.stdout)
    assert not doc["partial"] and doc["every"] == 3  # a strided run is complete, and says how it was scored
    per_all = next(iter(json.loads((tmp_path / "all" / "results.json").read_text())["per_frame"].values()))
    per = next(iter(json.loads((tmp_path / "third" / "results.json").read_text())["per_frame"].values()))
    n = len(per_all["frame"])
    assert per["frame"] == list(range(0, n, 3)) and len(per["frame"]) < n
    for key in ("iou/full", "chamfer_mm/full", "bend_err_deg"):
        assert per[key] == pytest.approx(per_all[key][::3])
    bad = cli("eval", str(pipe), *data, "--out", str(tmp_path / "bad"), "--every", "0")
    assert bad.returncode == 2 and "--every 0 is not valid; give a whole number >= 1" in bad.stderr
    assert "Traceback" not in bad.stderr and not (tmp_path / "bad" / "results.json").exists()
