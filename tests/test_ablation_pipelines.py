"""The three ablation pipelines (full GAT + cage + IDW, Cage + MLP, w/o Cage) are one file
with the deformer lines swapped, validate, and their deformer chain runs on checked-in data."""

from __future__ import annotations

import difflib

import numpy as np
import pytest
import yaml

from tactoflow.pipeline import load_pipeline

from .helpers import REPO_ROOT

ABL = REPO_ROOT / "pipelines" / "ablation"
VARIANTS = ("full", "mlp", "direct")


def _variant_block(text: str) -> tuple[str, str, str]:
    head, rest = text.split("  # ---- variant: deformer", 1)
    mid, tail = rest.split("  # ---- end variant", 1)
    return head, mid, tail


pytestmark = pytest.mark.usefixtures("torch_one_thread")  # tests/conftest.py


@pytest.mark.parametrize("variant", ["mlp", "direct"], ids=["mlp", "direct"])
def test_ablation_pipelines_differ_only_in_the_swapped_deformer_lines(variant):
    full = (ABL / "full.yaml").read_text()
    other = (ABL / f"{variant}.yaml").read_text()
    fh, fm, ft = _variant_block(full)
    oh, om, ot = _variant_block(other)
    assert ft == ot, "everything after the variant block must be identical"
    assert fh.splitlines()[1:] == oh.splitlines()[1:], "only the title comment may differ before the block"
    changed = [ln for ln in difflib.ndiff(fm.splitlines(), om.splitlines()) if ln[:2] in ("- ", "+ ")]
    if variant == "mlp":  # a pure swap: plugin and checkpoint lines
        assert len(changed) == 4
        assert all("plugin:" in ln or "checkpoint:" in ln for ln in changed), changed
    else:  # the direct regressor replaces deformer + ema + propagator and writes gaussians itself
        assert "plugin: deformer_direct" in om and "plugin: idw" not in om and "plugin: ema" not in om
        assert "outputs: {gaussians: gaussians}" in om


def test_mlp_under_continuation_differs_from_the_continuation_pipeline_only_in_the_deformer():
    base = (ABL / "propagator_continuation.yaml").read_text().splitlines()
    other = (ABL / "mlp_continuation.yaml").read_text().splitlines()
    body = [ln for ln in difflib.ndiff(base, other) if ln[:2] in ("- ", "+ ") and not ln[2:].startswith("#")]
    assert len(body) == 4 and all("plugin:" in ln or "checkpoint:" in ln for ln in body), body
    assert "deformer_mlp" in " ".join(body) and "checkpoints/mlp_small" in " ".join(body)


def test_strain_readout_under_continuation_differs_from_the_continuation_pipeline_in_four_params():
    base = (ABL / "propagator_continuation.yaml").read_text().splitlines()
    other = (ABL / "strain_continuation.yaml").read_text().splitlines()
    body = [ln[2:] for ln in difflib.ndiff(base, other) if ln[:2] in ("- ", "+ ") and not ln[2:].startswith("#")]
    assert len(body) == 4, body
    old_d, new_d, old_p, new_p = body
    assert new_d == old_d.replace("}", ", strain_readout: checkpoints/strain_beams12qr}")
    assert new_p == old_p.replace("}", ", strain: message, carry: body, shear: none}")


@pytest.mark.parametrize("variant", VARIANTS, ids=VARIANTS)
def test_ablation_pipelines_validate(variant, monkeypatch):
    monkeypatch.chdir(REPO_ROOT)
    spec = load_pipeline(str(ABL / f"{variant}.yaml"), [])
    plugins = [s.plugin for s in spec.stages]
    assert "render_splat" in plugins and plugins[0] == "mcap_replay"
    assert ("idw" in plugins) == (variant != "direct")


def _replay_tactile(n: int):
    """The pipelines' source + filter chain on the checked-in recording, via the stage harness."""
    from tactoflow.messages import RawFrame
    from tactoflow.recording import read_messages
    from tactoflow.testing import run_stage

    spec = yaml.safe_load((ABL / "full.yaml").read_text())
    params = {s["id"]: s.get("params", {}) for s in spec["stages"]}
    raw = [RawFrame.decode(m.data) for m in read_messages(REPO_ROOT / params["replay"]["path"])]
    out = run_stage("calibrate", params["calib"], inputs=[("raw", m) for m in raw[: 40 + n]])["out"]
    out = run_stage("iir_lowpass", params["lowpass"], inputs=[("in", m) for m in out])["out"]
    return run_stage("median", params["median"], inputs=[("in", m) for m in out])["out"], params


@pytest.mark.parametrize("variant", VARIANTS, ids=VARIANTS)
def test_ablation_deformer_chain_runs_on_checked_in_data(variant, monkeypatch):
    from tactoflow.testing import run_stage

    monkeypatch.chdir(REPO_ROOT)
    ck = {"full": "gat_small", "mlp": "mlp_small", "direct": "direct_small"}[variant]
    if not (REPO_ROOT / "checkpoints" / f"{ck}.json").is_file():
        pytest.skip(f"checkpoints/{ck}.* not shipped yet")
    tactile, _ = _replay_tactile(4)
    spec = yaml.safe_load((ABL / f"{variant}.yaml").read_text())
    st = {s["id"]: s for s in spec["stages"]}
    out = run_stage(st["deformer"]["plugin"], st["deformer"]["params"], inputs=[("tactile", m) for m in tactile])
    if variant != "direct":
        cages = run_stage("ema", st["smooth"]["params"], inputs=[("in", m) for m in out["cage"]])["out"]
        out = run_stage("idw", st["propagate"]["params"], inputs=[("cage", m) for m in cages])
    gs = out["gaussians"]
    assert len(gs) == 4
    assert gs[-1].means.shape == (20000, 3) and np.isfinite(gs[-1].means).all()


@pytest.mark.parametrize("variant", ["propagator_trilinear", "propagator_boundary_rigid", "propagator_continuation"])
def test_ablation_propagator_variants_differ_only_in_the_propagator_lines(variant, monkeypatch):
    full = (ABL / "full.yaml").read_text().splitlines()
    other = (ABL / f"{variant}.yaml").read_text().splitlines()
    changed = [ln for ln in difflib.ndiff(full[1:], other[1:]) if ln[:2] in ("- ", "+ ")]
    assert len(changed) == 4, changed  # the plugin line and its params line
    assert all("plugin:" in ln or "params:" in ln for ln in changed)
    monkeypatch.chdir(REPO_ROOT)
    spec = load_pipeline(str(ABL / f"{variant}.yaml"), [])
    assert spec.stage("propagate").plugin == variant.split("_", 1)[1]
