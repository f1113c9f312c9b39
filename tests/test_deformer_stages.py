"""Deformer stages (deformer_gat, deformer_mlp, deformer_direct) and the ema stage, driven
through the stage harness: checkpoints by path, bad checkpoints, NaN frames, time input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tactoflow.errors import TactoflowError
from tactoflow.geometry.cage import make_cage, save_cage
from tactoflow.geometry.gaussians import Gaussians
from tactoflow.geometry.ply import write_ply
from tactoflow.learn.checkpoint import save_checkpoint
from tactoflow.learn.models import DirectRegressor, GATCageDeformer, MLPCageDeformer
from tactoflow.messages import CageDisplacement, TactileFrame
from tactoflow.testing import make_stage, run_stage

from .helpers import REPO_ROOT

ROT = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # cage x along world y


pytestmark = pytest.mark.usefixtures("torch_one_thread")  # tests/conftest.py


def _cage(res=(4, 3, 5)):
    return make_cage(np.array([1.0, 2.0, 3.0]), ROT[:, 2], ROT[:, 0], footprint_mm=(30, 30), depth_mm=6,
                     outward_mm=2, resolution=res)


def _frame(i=0, hw=(10, 10), value=None):
    rng = np.random.default_rng(i)
    v = rng.random(hw, dtype=np.float32) * 0.3 if value is None else np.full(hw, value, np.float32)
    return TactileFrame(patch_id=0, time_ns=1_000_000_000 + i * 5_000_000, values=v, seq=i)


def _save(tmp_path, name, model, cage, time=None):
    torch.manual_seed(1)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))  # non-trivial outputs
    model.set_normalisation(torch.full((10, 10), 0.1), torch.full((10, 10), 0.2), 2.5)
    save_checkpoint(tmp_path / name, model, extra={"cage": cage.to_dict(), "time": time or {}})
    return str(tmp_path / name)


@pytest.fixture
def gat_ckpt(tmp_path):
    cage = _cage()
    torch.manual_seed(0)
    m = GATCageDeformer(cage_dims=cage.shape, feat_dim=16, hidden=16, graph_dim=8, head_dim=8)
    return _save(tmp_path, "gat", m, cage), m.eval(), cage


def _gaussians(points):
    n = len(points)
    return Gaussians(means=points.astype(np.float32), scales=np.full((n, 3), 0.5, np.float32),
                     quats=np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)), opacities=np.full(n, 0.8, np.float32),
                     sh=np.zeros((n, 1, 3), np.float32))


def test_deformer_gat_emits_the_checkpoint_model_output(gat_ckpt):
    path, model, cage = gat_ckpt
    frames = [_frame(i) for i in range(3)]
    out, ctx = run_stage("deformer_gat", {"checkpoint": path, "device": "cpu"},
                         inputs=[("tactile", f) for f in frames], return_context=True)
    msgs = out["cage"]
    assert len(msgs) == 3 and all(isinstance(m, CageDisplacement) for m in msgs)
    assert msgs[0].dims == tuple(cage.shape)
    np.testing.assert_allclose(msgs[0].nodes, cage.nodes_local, atol=1e-5)
    with torch.no_grad():
        want = model._forward_reference(torch.from_numpy(frames[1].values)[None])[0].numpy()
    np.testing.assert_allclose(msgs[1].displacement, want, rtol=1e-4, atol=1e-5)
    assert np.abs(msgs[1].displacement).max() > 1e-3  # not all zeros
    assert msgs[2].time_ns == frames[2].time_ns


def test_deformer_checkpoint_opens_by_stem_or_either_file(gat_ckpt):
    path, _, _ = gat_ckpt
    outs = [run_stage("deformer_gat", {"checkpoint": p}, inputs=[("tactile", _frame())])["cage"][0].displacement
            for p in (path, path + ".safetensors", path + ".json")]
    np.testing.assert_array_equal(outs[0], outs[1])
    np.testing.assert_array_equal(outs[0], outs[2])


def test_deformer_nan_frame_is_rejected_and_counted(gat_ckpt):
    path, _, _ = gat_ckpt
    bad = _frame(1)
    bad.values[3, 4] = np.nan
    out, ctx = run_stage("deformer_gat", {"checkpoint": path},
                         inputs=[("tactile", _frame(0)), ("tactile", bad), ("tactile", _frame(2, value=np.inf)),
                                 ("tactile", _frame(3))], return_context=True)
    assert len(out["cage"]) == 2
    assert ctx.counters["rejected_nonfinite"] == 2
    assert all(np.isfinite(m.displacement).all() for m in out["cage"])


def test_deformer_checkpoint_for_another_cage_names_both_shapes(gat_ckpt, tmp_path):
    path, _, _ = gat_ckpt
    other = save_cage(tmp_path / "cage15.json", _cage(15))
    with pytest.raises(TactoflowError, match=r"4x3x5 cage \(60 nodes\).*15x15x15 cage \(3375 nodes\)"):
        run_stage("deformer_gat", {"checkpoint": path, "cage": str(other)}, inputs=[("tactile", _frame())])


def test_deformer_frame_of_another_sensor_grid_names_both(gat_ckpt):
    path, _, _ = gat_ckpt
    with pytest.raises(TactoflowError, match=r"tactile frame is 8x12 .* trained on 10x10"):
        run_stage("deformer_gat", {"checkpoint": path}, inputs=[("tactile", _frame(hw=(8, 12)))])


@pytest.mark.parametrize("damage", ["truncate", "garbage_json", "missing_weights"],
                         ids=["truncated-weights", "corrupt-json", "missing-weights"])
def test_deformer_corrupt_checkpoint_is_a_clear_error(gat_ckpt, damage):
    path, _, _ = gat_ckpt
    w, c = path + ".safetensors", path + ".json"
    if damage == "truncate":
        data = open(w, "rb").read()
        open(w, "wb").write(data[: len(data) // 2])
        match = "truncated, corrupt"
    elif damage == "garbage_json":
        open(c, "w").write("{not json")
        match = "corrupt"
    else:
        import os

        os.remove(w)
        match = "not found"
    with pytest.raises(TactoflowError, match=match):
        run_stage("deformer_gat", {"checkpoint": path}, inputs=[("tactile", _frame())])


def test_deformer_gat_refuses_an_mlp_checkpoint(tmp_path):
    cage = _cage()
    path = _save(tmp_path, "mlp", MLPCageDeformer(cage_dims=cage.shape, feat_dim=16, hidden=16), cage)
    with pytest.raises(TactoflowError, match="holds a 'mlp' model.*deformer_mlp"):
        run_stage("deformer_gat", {"checkpoint": path}, inputs=[("tactile", _frame())])
    out = run_stage("deformer_mlp", {"checkpoint": path}, inputs=[("tactile", _frame())])
    assert out["cage"][0].displacement.shape == (cage.n_nodes, 3)


def test_deformer_cuda_without_gpu_is_a_clear_error(gat_ckpt):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(TactoflowError, match="no CUDA device"):
        run_stage("deformer_gat", {"checkpoint": gat_ckpt[0], "device": "cuda"}, inputs=[("tactile", _frame())])


def test_deformer_phase_time_input_follows_the_frame_clock(tmp_path):
    cage = _cage()
    torch.manual_seed(0)
    m = GATCageDeformer(cage_dims=cage.shape, time_mode="phase", feat_dim=16, hidden=16, graph_dim=8, head_dim=8)
    path = _save(tmp_path, "phase", m, cage, time={"mode": "phase", "phase_period_s": 0.02})
    f0, f1 = _frame(0), _frame(0)
    f1.time_ns = f0.time_ns + 5_000_000  # 5 ms later = phase 0.25
    out = run_stage("deformer_gat", {"checkpoint": path}, inputs=[("tactile", f0), ("tactile", f1)])["cage"]
    with torch.no_grad():
        want = m.eval()._forward_reference(torch.from_numpy(f1.values)[None], torch.tensor([0.25]))[0].numpy()
    np.testing.assert_allclose(out[1].displacement, want, rtol=1e-4, atol=1e-5)
    assert not np.allclose(out[0].displacement, out[1].displacement)  # same frame, other phase


def test_deformer_normalised_time_needs_a_duration(tmp_path):
    cage = _cage()
    m = GATCageDeformer(cage_dims=cage.shape, time_mode="normalised", feat_dim=16, hidden=16, graph_dim=8, head_dim=8)
    path = _save(tmp_path, "norm", m, cage, time={"mode": "normalised"})
    with pytest.raises(TactoflowError, match="sequence_duration_s"):
        run_stage("deformer_gat", {"checkpoint": path}, inputs=[("tactile", _frame())])
    out = run_stage("deformer_gat", {"checkpoint": path, "sequence_duration_s": 1.0}, inputs=[("tactile", _frame())])
    assert len(out["cage"]) == 1


def test_deformer_body_axis_reaches_an_axis_checkpoint_and_is_refused_by_others(tmp_path, gat_ckpt):
    cage = _cage()
    torch.manual_seed(0)
    m = GATCageDeformer(cage_dims=cage.shape, axis_input=True, feat_dim=16, hidden=16, graph_dim=8, head_dim=8)
    path = _save(tmp_path, "axis", m, cage)  # _save moves the FiLM weights off zero too
    f = _frame(3)
    outs = {a: run_stage("deformer_gat", {"checkpoint": path, "body_axis_deg": a}, inputs=[("tactile", f)])["cage"][0]
            for a in (0.0, -45.0, 135.0)}
    with torch.no_grad():
        want = m.eval()._forward_reference(torch.from_numpy(f.values)[None], None, torch.tensor([-45.0]))[0].numpy()
    np.testing.assert_allclose(outs[-45.0].displacement, want, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(outs[135.0].displacement, want, rtol=1e-4, atol=1e-5)  # an axis: -45 == 135
    assert np.abs(outs[0.0].displacement - want).max() > 1e-3
    # the default 0 is the rows-along-the-body mount; an axis-blind checkpoint refuses any other value
    default = run_stage("deformer_gat", {"checkpoint": path}, inputs=[("tactile", f)])["cage"][0]
    np.testing.assert_array_equal(default.displacement, outs[0.0].displacement)
    with pytest.raises(TactoflowError, match="trained without axis_input.*remove params.body_axis_deg"):
        run_stage("deformer_gat", {"checkpoint": gat_ckpt[0], "body_axis_deg": 30}, inputs=[("tactile", f)])


def test_deformer_bfloat16_stays_close_to_float32(gat_ckpt):
    path, _, _ = gat_ckpt
    f = [("tactile", _frame(4))]
    a = run_stage("deformer_gat", {"checkpoint": path}, inputs=f)["cage"][0].displacement
    b = run_stage("deformer_gat", {"checkpoint": path, "precision": "bfloat16"}, inputs=f)["cage"][0].displacement
    scale = np.abs(a).max()
    assert np.abs(a - b).max() <= 0.05 * scale + 1e-3


def _gat(cage, seed, **kw):
    torch.manual_seed(seed)
    return GATCageDeformer(cage_dims=cage.shape, feat_dim=16, hidden=16, graph_dim=8, head_dim=8, **kw)


def test_deformer_ensemble_outputs_the_mean_of_its_checkpoints(tmp_path, gat_ckpt):
    path, _, cage = gat_ckpt
    others = [_save(tmp_path, f"gat_s{s}", _gat(cage, s), cage) for s in (5, 6)]
    frames = [("tactile", _frame(i)) for i in range(2)]
    single = [np.stack([m.displacement for m in run_stage("deformer_gat", {"checkpoint": p}, inputs=frames)["cage"]])
              for p in (path, *others)]
    out, ctx = run_stage("deformer_gat", {"checkpoint": path, "ensemble": others}, inputs=frames, return_context=True)
    got = np.stack([m.displacement for m in out["cage"]])
    np.testing.assert_allclose(got, np.mean(single, axis=0), rtol=1e-5, atol=1e-6)
    assert min(np.abs(got - s).max() for s in single) > 1e-3  # not any one member
    assert any("mean of 3 checkpoints" in line for line in ctx.logs)


def test_deformer_ensemble_refuses_checkpoints_trained_unlike(tmp_path, gat_ckpt):
    path, _, cage = gat_ckpt
    f = [("tactile", _frame())]
    torch.manual_seed(0)
    mlp = _save(tmp_path, "mlp", MLPCageDeformer(cage_dims=cage.shape, feat_dim=16, hidden=16), cage)
    with pytest.raises(TactoflowError, match="holds a 'mlp' model, the stage expects 'gat'"):
        run_stage("deformer_gat", {"checkpoint": path, "ensemble": [mlp]}, inputs=f)
    axis = _save(tmp_path, "axis", _gat(cage, 3, axis_input=True), cage)
    with pytest.raises(TactoflowError, match="has axis_input True but checkpoint .* has False; ensemble only"):
        run_stage("deformer_gat", {"checkpoint": path, "ensemble": [axis]}, inputs=f)
    moved = make_cage(np.array([1.0, 2.0, 9.0]), ROT[:, 2], ROT[:, 0], footprint_mm=(30, 30), depth_mm=6,
                      outward_mm=2, resolution=cage.shape)
    elsewhere = _save(tmp_path, "elsewhere", _gat(moved, 4), moved)
    with pytest.raises(TactoflowError, match="trained on another cage than"):
        run_stage("deformer_gat", {"checkpoint": path, "ensemble": [elsewhere]}, inputs=f)
    with pytest.raises(TactoflowError, match=r"4x3x5 cage \(60 nodes\)"):
        small = _cage((3, 3, 3))
        run_stage("deformer_gat", {"checkpoint": path, "ensemble": [_save(tmp_path, "small", _gat(small, 4), small)]},
                  inputs=f)


@pytest.fixture
def direct_ckpt(tmp_path):
    cage = _cage()
    rng = np.random.default_rng(0)
    world = cage.to_world(rng.uniform(-10, 10, (40, 3)))
    ply = tmp_path / "obj.ply"
    write_ply(ply, _gaussians(world))
    from tactoflow.geometry.ply import read_ply

    local = cage.to_local(read_ply(ply).means).astype(np.float32)
    torch.manual_seed(0)
    m = DirectRegressor(points=torch.from_numpy(local), feat_dim=16, hidden=16)
    return _save(tmp_path, "direct", m, cage), m.eval(), cage, ply


def test_deformer_direct_emits_deformed_gaussians_in_world(direct_ckpt):
    from tactoflow.geometry.ply import read_ply

    path, model, cage, ply = direct_ckpt
    f = _frame(2)
    out = run_stage("deformer_direct", {"checkpoint": path, "object": str(ply)}, inputs=[("tactile", f)])["gaussians"]
    g = out[0]
    with torch.no_grad():
        d_local = model(torch.from_numpy(f.values)[None])[0].numpy()
    want = read_ply(ply).means + cage.vectors_to_world(d_local)
    np.testing.assert_allclose(g.means, want, rtol=1e-5, atol=1e-4)
    assert g.gaussians is not None and g.gaussians.n == 40


def test_deformer_direct_refuses_another_object(direct_ckpt, tmp_path):
    path, _, _, _ = direct_ckpt
    other = tmp_path / "other.ply"
    write_ply(other, _gaussians(np.random.default_rng(1).uniform(-5, 5, (41, 3))))
    with pytest.raises(TactoflowError, match="41 Gaussians but checkpoint .* predicts 40"):
        run_stage("deformer_direct", {"checkpoint": path, "object": str(other)}, inputs=[("tactile", _frame())])


def _cage_msg(i, d, dims=(2, 1, 1)):
    return CageDisplacement(time_ns=i, dims=dims, nodes=np.zeros((2, 3), np.float32),
                            displacement=np.asarray(d, np.float32))


def test_ema_smooths_rejects_nan_and_alpha_is_live():
    stage = make_stage("ema", {"alpha": 0.5})
    from tactoflow.testing import HarnessContext

    ctx = HarnessContext("ema", {"in": "in"}, {"in": CageDisplacement.type_name})
    stage.start(ctx)
    stage.process("in", _cage_msg(0, np.ones((2, 3))), ctx)
    stage.process("in", _cage_msg(1, 3 * np.ones((2, 3))), ctx)
    stage.process("in", _cage_msg(2, np.full((2, 3), np.nan)), ctx)
    assert stage.set_param("alpha", 1.0) == 1.0
    stage.process("in", _cage_msg(3, 7 * np.ones((2, 3))), ctx)
    with pytest.raises(TactoflowError):
        stage.set_param("alpha", 0.0)
    stage.stop(ctx)
    got = [float(m.displacement[0, 0]) for m in ctx.outputs["out"]]
    assert got == [1.0, 2.0, 7.0]
    assert ctx.counters["rejected_nonfinite"] == 1
    assert all(m.strain is None for m in ctx.outputs["out"])


def test_ema_smooths_a_deformers_strain_rates_alike():
    from dataclasses import replace

    from tactoflow.testing import HarnessContext

    stage = make_stage("ema", {"alpha": 0.5})
    ctx = HarnessContext("ema", {"in": "in"}, {"in": CageDisplacement.type_name})
    stage.start(ctx)
    for t, (d, s) in enumerate(((1.0, (0.01, -0.02)), (3.0, (0.03, 0.02)))):
        stage.process("in", replace(_cage_msg(t, np.full((2, 3), d)), strain=s), ctx)
    stage.stop(ctx)
    out = ctx.outputs["out"]
    assert [float(m.displacement[0, 0]) for m in out] == [1.0, 2.0]
    np.testing.assert_allclose([m.strain for m in out], [(0.01, -0.02), (0.02, 0.0)], atol=1e-7)


def test_shipped_checkpoints_run_the_chain():
    ck = REPO_ROOT / "checkpoints"
    if not (ck / "gat_small.json").is_file():
        pytest.skip("checkpoints/gat_small.* not shipped yet")
    cfg = json.loads((ck / "gat_small.json").read_text())
    assert cfg["cage_dims"] == [15, 15, 15] and cfg["sensor_hw"] == [10, 10]
    for name in ("gat_small", "gat_beams", "mlp_small", "direct_small"):
        if not (ck / f"{name}.json").is_file():
            continue
        size = (ck / f"{name}.safetensors").stat().st_size
        assert size <= 5 * 2**20, f"{name} is {size} bytes (> 5 MB)"
        kind = name.split("_")[0]
        params = {"checkpoint": str(ck / name)}
        if kind == "direct":
            params["object"] = str(ck / "fabric_object.ply")
        out = run_stage(f"deformer_{kind}", params, inputs=[("tactile", _frame())])
        d = out["gaussians"][0].means if kind == "direct" else out["cage"][0].displacement
        assert d.shape == ((20000, 3) if kind == "direct" else (3375, 3)) and np.isfinite(d).all()
    # the second rig's GAT (configs/train_beams.yaml) swaps in for gat_small: the same cage and model shape
    beams = json.loads((ck / "gat_beams.json").read_text())
    assert {k: beams[k] for k in ("kind", "cage_dims", "sensor_hw")} == {k: cfg[k] for k in ("kind", "cage_dims", "sensor_hw")}


def test_deformer_direct_ensemble_checks_and_averages_every_member(direct_ckpt, tmp_path):
    path, model, cage, ply = direct_ckpt
    torch.manual_seed(7)
    other = _save(tmp_path, "direct_b", DirectRegressor(points=model.points.clone(), feat_dim=16, hidden=16), cage)
    f = [("tactile", _frame(2))]
    one = [run_stage("deformer_direct", {"checkpoint": p, "object": str(ply)}, inputs=f)["gaussians"][0].means
           for p in (path, other)]
    both = run_stage("deformer_direct", {"checkpoint": path, "object": str(ply), "ensemble": [other]},
                     inputs=f)["gaussians"][0].means
    np.testing.assert_allclose(both, 0.5 * (one[0] + one[1]), rtol=1e-5, atol=1e-4)
    assert np.abs(one[0] - one[1]).max() > 1e-3
    torch.manual_seed(8)
    shifted = _save(tmp_path, "direct_c", DirectRegressor(points=model.points + 1.0, feat_dim=16, hidden=16), cage)
    with pytest.raises(TactoflowError, match="differ from checkpoint .*direct_c's by up to 1 mm"):
        run_stage("deformer_direct", {"checkpoint": path, "object": str(ply), "ensemble": [shifted]}, inputs=f)


def test_cage_deformer_with_a_strain_readout_stamps_its_rates_on_each_cage_message(tmp_path):
    """deformer_gat + strain_readout: each cage message carries the readout's (bend, twist) rates for the
    frame at the stage's body_axis_deg; without it none; a readout for another grid is refused."""
    from tactoflow.learn.strain import StrainReadout

    ck = REPO_ROOT / "checkpoints"
    frames = [_frame(i) for i in range(3)]
    params = {"checkpoint": str(ck / "gat_small"), "body_axis_deg": -45.0, "threads": 1}
    for name in ("strain_beams", "strain_beams12q", "strain_beams12qr"):  # linear; quad (row and column profiles); quad_roots
        out = run_stage("deformer_gat", {**params, "strain_readout": str(ck / name)},
                        inputs=[("tactile", f) for f in frames])["cage"]
        readout = StrainReadout.load(ck / name)
        for f, m in zip(frames, out):
            np.testing.assert_allclose(m.strain, readout.predict(f.values, -45.0), rtol=1e-6, atol=1e-9)
    plain = run_stage("deformer_gat", params, inputs=[("tactile", frames[0])])["cage"][0]
    assert plain.strain is None
    np.testing.assert_array_equal(plain.displacement, out[0].displacement)  # the cage is the same either way
    # its start-up line names a rate the readout barely reads at the stage's mount (in sample, on its rig)
    logs = {a: run_stage("deformer_gat", {**params, "body_axis_deg": a, "strain_readout": str(ck / "strain_beams12qs")},
                         inputs=[("tactile", frames[0])], return_context=True)[1].logs for a in (0.0, -45.0)}
    start = {a: next(ln for ln in v if "strain readout" in ln) for a, v in logs.items()}
    assert "the map reads its own training sequences' twist with an in-sample gain of only 0.7" in start[0.0]
    assert start[0.0].endswith("turn the patch 45 deg to the body for twisting robots)")
    assert "in-sample gain" not in start[-45.0]
    rng = np.random.default_rng(0)
    StrainReadout.fit({0.0: [rng.normal(size=(20, 4, 4))]}, {0.0: [rng.normal(size=(20, 2))]}, 0.05).save(tmp_path / "g4")
    with pytest.raises(TactoflowError, match="was fitted on 4x4 frames, checkpoint .* on 10x10"):
        run_stage("deformer_gat", {**params, "strain_readout": str(tmp_path / "g4")}, inputs=[("tactile", frames[0])])
