"""Deformer networks: shapes, real PyG layers, fast path == PyG reference, time embedding."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import pytest
import torch
from torch_geometric.nn import GATConv, GraphConv

from tactoflow.errors import TactoflowError
from tactoflow.learn.models import (
    DirectRegressor,
    GATCageDeformer,
    MLPCageDeformer,
    SensorEncoder,
    build_model,
    grid_edge_index,
    time_embedding,
)

warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
SMALL = dict(feat_dim=16, hidden=32, graph_dim=16, head_dim=16)


pytestmark = pytest.mark.usefixtures("torch_one_thread")  # tests/conftest.py


def _close(out: torch.Tensor, ref: torch.Tensor) -> None:
    """float32 twins: summation order differs, so the absolute slack scales with the output
    (both paths are ~3e-7 x max|out| from a float64 run of the PyG path)."""
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-5 + 2e-6 * float(ref.abs().max()))


def _randomise(m: torch.nn.Module, seed: int = 0) -> None:
    """Non-trivial attention: PyG initialises bias to zero and attention vectors small."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.5)


@pytest.mark.parametrize("time_mode", ["off", "normalised", "phase"], ids=lambda s: s)
@pytest.mark.parametrize("kind", ["gat", "mlp", "direct"], ids=lambda s: s)
def test_models_output_shapes(kind, time_mode):
    dims, hw = (3, 4, 5), (10, 8)
    if kind == "gat":
        m = GATCageDeformer(cage_dims=dims, sensor_hw=hw, time_mode=time_mode, **SMALL)
        n = 60
    elif kind == "mlp":
        m = MLPCageDeformer(cage_dims=dims, sensor_hw=hw, time_mode=time_mode, feat_dim=16, hidden=32)
        n = 60
    else:
        n = 37
        m = DirectRegressor(points=torch.rand(n, 3) * 20, sensor_hw=hw, time_mode=time_mode, feat_dim=16, hidden=32)
    frames, t = torch.randn(2, *hw), torch.rand(2)
    out = m(frames, t)
    assert out.shape == (2, n, 3)
    out.sum().backward()  # trainable end to end
    with torch.inference_mode():
        assert m.eval()(frames, t).shape == (2, n, 3)


def test_sensor_encoder_any_grid():
    enc = SensorEncoder(feat_dim=24)
    assert enc(torch.randn(3, 1, 10, 10)).shape == (3, 24)
    assert enc(torch.randn(1, 1, 20, 30)).shape == (1, 24)


def test_gat_uses_real_pyg_layers():
    m = GATCageDeformer(cage_dims=(3, 3, 3), **SMALL)
    assert isinstance(m.gat1, GATConv) and isinstance(m.gat2, GATConv)
    assert isinstance(m.gconv, GraphConv)
    assert m.gat1.heads == 4 and m.gat2.heads == 4 and m.gat2.out_channels * 4 == 32
    called = []
    for layer in (m.gat1, m.gat2, m.gconv):
        layer.register_forward_hook(lambda mod, i, o: called.append(type(mod).__name__))
    m(torch.randn(2, 10, 10))  # gradients on: the PyG path
    assert called == ["GATConv", "GATConv", "GraphConv"]


def test_gat_leaves_no_pyg_template_files_in_tmpdir(tmp_path):
    """PyG writes its generated propagate modules to $TMPDIR and keeps them; building a GAT
    deformer (and running both of its paths) must leave that folder as it found it."""
    code = ("import torch\n"
            "from tactoflow.learn.models import GATCageDeformer\n"
            "m = GATCageDeformer(cage_dims=(3, 3, 3), feat_dim=16, hidden=32, graph_dim=16, head_dim=16)\n"
            "m(torch.randn(2, 10, 10))\n"
            "with torch.inference_mode():\n"
            "    m.eval()(torch.randn(1, 10, 10))\n"
            "print('ran')\n")
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "ran", proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("torch_geometric")) == []


def test_gat_paper_defaults():
    m = GATCageDeformer(cage_dims=(2, 2, 2))
    assert (m.hidden, m.heads) == (256, 4)
    assert m.gat1.out_channels == 64 and m.gat1.in_channels == 3 + 128


@pytest.mark.parametrize(
    "act,time_mode,dims", [("relu", "off", (4, 4, 4)), ("elu", "phase", (3, 4, 5)), ("relu", "normalised", (5, 2, 3))],
    ids=["relu-off-4^3", "elu-phase-3x4x5", "relu-normalised-5x2x3"],
)  # fmt: skip
def test_gat_fast_path_matches_pyg_reference(act, time_mode, dims):
    m = GATCageDeformer(cage_dims=dims, time_mode=time_mode, act=act, **SMALL).eval()
    _randomise(m, seed=1)
    frames, t = torch.randn(3, 10, 10), torch.rand(3)
    with torch.no_grad():
        ref = m._forward_reference(frames, t)
        fast = m._forward_fast(frames, t)
    assert ref.abs().max() > 0.1  # not a trivial comparison
    _close(fast, ref)


def test_gat_fast_path_bfloat16_projections_stay_close_to_float32():
    """Under bf16 autocast only the two dense projections run in bf16 (float32 accumulation)."""
    m = GATCageDeformer(cage_dims=(5, 5, 5), hidden=256).eval()
    _randomise(m, seed=3)
    frames = torch.randn(2, 10, 10)
    with torch.inference_mode():
        ref = m._forward_reference(frames)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = m(frames)
    assert low.dtype == torch.float32 and ref.abs().max() > 0.1
    err = (low - ref).abs().max() / ref.abs().max()
    assert 0 < err < 0.03, float(err)  # bf16 really ran (not bit-equal) and stayed within 3 %


def test_gat_fast_path_on_irregular_graph():
    """Any edge_index (varying degree, duplicate self loops) gives the same as PyG."""
    g = torch.Generator().manual_seed(3)
    c = 27
    ei = torch.randint(0, c, (2, 90), generator=g)
    ei = torch.cat([ei, torch.tensor([[0, 5], [0, 5]])], dim=1)  # explicit self loops
    ei = torch.unique(ei, dim=1)
    m = GATCageDeformer(cage_dims=(3, 3, 3), edge_index=ei, **SMALL).eval()
    _randomise(m, seed=4)
    frames = torch.randn(2, 10, 10)
    with torch.no_grad():
        _close(m._forward_fast(frames), m._forward_reference(frames))


@pytest.mark.parametrize("numba_kernel", [True, False], ids=["numba-kernel", "torch-ops"])
def test_gat_fast_path_both_message_passing_kernels_match_pyg(numba_kernel, monkeypatch):
    """The numba kernel (CPU default) and the torch ops agree with PyG, padded slots included."""
    import tactoflow.learn.models as models

    monkeypatch.setattr(models, "USE_NUMBA_ATTEND", numba_kernel)
    g = torch.Generator().manual_seed(5)
    ei = torch.unique(torch.randint(0, 27, (2, 70), generator=g), dim=1)  # degrees vary: padded table
    m = GATCageDeformer(cage_dims=(3, 3, 3), edge_index=ei, **SMALL).eval()
    _randomise(m, seed=6)
    frames = torch.randn(2, 10, 10)
    with torch.no_grad():
        _close(m._forward_fast(frames), m._forward_reference(frames))


@pytest.mark.parametrize(
    "path,act,time_mode,dims,irregular",
    [("_forward_grid", "relu", "off", (4, 3, 5), False), ("_forward_grid", "elu", "phase", (2, 5, 3), False),
     ("_forward_table", "relu", "normalised", (3, 3, 3), False), ("_forward_table", "elu", "off", (3, 3, 3), True)],
    ids=["grid-relu-4x3x5", "grid-elu-phase-2x5x3", "table-relu-3^3", "table-irregular"],
)  # fmt: skip
def test_gat_training_paths_match_pyg_outputs_and_gradients(path, act, time_mode, dims, irregular):
    """The differentiable training paths (grid shifts, neighbour table) are the PyG layers' twins."""
    ei = None
    if irregular:
        g = torch.Generator().manual_seed(7)
        ei = torch.unique(torch.randint(0, 27, (2, 80), generator=g), dim=1)
    m = GATCageDeformer(cage_dims=dims, time_mode=time_mode, act=act, edge_index=ei, **SMALL)
    _randomise(m, seed=2)
    m.double()  # float64: saturated attention makes float32 gradients ill-conditioned to compare
    assert m._is_grid == (not irregular)
    frames, t = torch.randn(3, 10, 10, dtype=torch.float64), torch.rand(3, dtype=torch.float64)
    out, ref = getattr(m, path)(frames, t), m._forward_reference(frames, t)
    assert ref.abs().max() > 0.1
    torch.testing.assert_close(out, ref, rtol=1e-9, atol=1e-9)
    params = [p for p in m.parameters() if p.requires_grad]
    g_out = torch.autograd.grad((out**2).sum(), params, allow_unused=True)
    g_ref = torch.autograd.grad((ref**2).sum(), params, allow_unused=True)
    scale = max(float(b.abs().max()) for b in g_ref if b is not None)  # att_dst's true gradient is ~0
    for a, b in zip(g_out, g_ref):
        if b is None:
            continue
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-12 * scale)
    m.train_path = "fast"  # forward() with gradients on then takes the twin
    torch.testing.assert_close(m(frames, t), ref, rtol=1e-9, atol=1e-9)


def test_gat_fast_cache_follows_weight_changes():
    m = GATCageDeformer(cage_dims=(3, 3, 3), **SMALL).eval()
    _randomise(m, seed=5)
    frames = torch.randn(1, 10, 10)
    with torch.inference_mode():
        before = m(frames)
    _randomise(m, seed=6)  # e.g. an optimiser step or load_state_dict
    with torch.no_grad():
        after, ref = m(frames), m._forward_reference(frames)
    assert not torch.allclose(before, after)
    _close(after, ref)


def test_mlp_cached_projection_matches_training_path():
    m = MLPCageDeformer(cage_dims=(3, 3, 3), feat_dim=16, hidden=32)
    _randomise(m)
    frames = torch.randn(2, 10, 10)
    grad_out = m(frames).detach()
    with torch.inference_mode():
        torch.testing.assert_close(m.eval()(frames), grad_out, rtol=1e-5, atol=1e-6)


def test_grid_edge_index_is_six_neighbour():
    nx, ny, nz = 3, 4, 5
    ei = grid_edge_index(nx, ny, nz)
    e_expected = 2 * ((nx - 1) * ny * nz + nx * (ny - 1) * nz + nx * ny * (nz - 1))
    assert ei.shape == (2, e_expected)
    pairs = set(map(tuple, ei.T.tolist()))
    assert len(pairs) == e_expected  # no duplicates
    assert all((b, a) in pairs for a, b in pairs)  # symmetric
    deg = torch.bincount(ei[1], minlength=nx * ny * nz)
    assert deg.max() == 6 and deg.min() == 3  # interior / corner nodes
    # C order: node (ix, iy, iz) = (ix * ny + iy) * nz + iz; its +z neighbour is id + 1
    assert (1, 2) in pairs and (0, nz) in pairs and (0, ny * nz) in pairs and (nz - 1, nz) not in pairs


def test_time_embedding_modes():
    t = torch.tensor([0.0, 0.25, 1.0])
    assert time_embedding(t, "off").shape == (3, 0)
    e = time_embedding(t, "normalised")
    assert e.shape == (3, 12)
    assert not torch.allclose(e[0], e[2])  # start and end of a sequence differ
    p = time_embedding(t, "phase")
    torch.testing.assert_close(p[0], p[2], atol=1e-5, rtol=0)  # phase wraps seamlessly
    with pytest.raises(TactoflowError, match="time_mode"):
        time_embedding(t, "clock")


def test_models_reject_bad_inputs():
    m = GATCageDeformer(cage_dims=(2, 2, 2), time_mode="phase", **SMALL)
    with pytest.raises(TactoflowError, match=r"\[B, 10, 10\]"):
        m(torch.randn(1, 8, 8), torch.rand(1))
    with pytest.raises(TactoflowError, match="needs t"):
        m(torch.randn(1, 10, 10))
    with pytest.raises(TactoflowError, match="time_mode"):
        MLPCageDeformer(cage_dims=(2, 2, 2), time_mode="wallclock")
    with pytest.raises(TactoflowError, match="points"):
        DirectRegressor(points=torch.rand(5, 2))
    with pytest.raises(TactoflowError, match="edge_index"):
        GATCageDeformer(cage_dims=(2, 2, 2), edge_index=torch.tensor([[0, 9], [1, 0]]), **SMALL)


# --- modulated readout ---------------------------------------------------------------------


def test_modulated_readout_starts_as_the_plain_head_and_every_path_agrees():
    plain = GATCageDeformer(cage_dims=(4, 3, 5), act="elu", **SMALL)
    mod = GATCageDeformer(cage_dims=(4, 3, 5), act="elu", readout="modulated", **SMALL)
    assert mod.config()["readout"] == "modulated" and plain.config()["readout"] == "mlp"
    _randomise(plain, seed=3)
    state = {k: v for k, v in plain.state_dict().items()}
    missing = mod.load_state_dict(state, strict=False).missing_keys
    assert sorted(missing) == ["head_mod.bias", "head_mod.weight"]  # zero-initialised
    frames = torch.randn(3, 10, 10)
    with torch.no_grad():
        torch.testing.assert_close(mod._forward_reference(frames), plain._forward_reference(frames))
    _randomise(mod, seed=4)  # now a frame-dependent output layer
    with torch.no_grad():
        ref = mod._forward_reference(frames)
        _close(mod.eval()._forward_fast(frames, None), ref)
        _close(mod._forward_grid(frames, None), ref)
        _close(mod._forward_table(frames, None), ref)
    # the modulation makes the node-wise output depend on the frame multiplicatively: the same
    # node features read out with another frame's weights give another field
    assert (ref[0] - ref[1]).abs().max() > 0.1


def test_modulated_readout_of_the_mlp_deformer_and_a_bad_readout():
    m = MLPCageDeformer(cage_dims=(3, 3, 3), hidden=16, depth=3, readout="modulated", feat_dim=16)
    assert m.config()["readout"] == "modulated"
    frames = torch.randn(2, 10, 10)
    y0 = m(frames)
    _randomise(m, seed=5)
    y1 = m(frames)
    assert y0.shape == y1.shape == (2, 27, 3)
    with torch.no_grad():
        assert torch.allclose(m(frames), y1)  # the inference cache gives the training path's output
    with pytest.raises(TactoflowError, match="readout 'film' is not one of 'mlp', 'modulated', 'basis'"):
        GATCageDeformer(cage_dims=(3, 3, 3), readout="film", **SMALL)


# --- basis readout -------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["gat", "mlp"])
def test_basis_readout_is_k_frame_independent_fields_times_frame_coefficients(kind):
    k = 4
    kw = SMALL if kind == "gat" else dict(feat_dim=16, hidden=16, depth=3)
    m = build_model(kind, cage_dims=(4, 3, 5), readout="basis", basis=k, **kw)
    assert m.config()["readout"] == "basis" and m.config()["basis"] == k
    _randomise(m, seed=7)
    frames = torch.randn(12, 10, 10)
    y = m(frames)  # gradients on: the node network runs
    assert y.shape == (12, 60, 3)
    y.square().sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in m.parameters())
    # every coordinate of every frame's field lies in the span of the same K node fields:
    # [frames, nodes] has rank K per coordinate (12 frames, 60 nodes)
    for d in range(3):
        sv = torch.linalg.svdvals(y[:, :, d].detach().double())
        assert sv[k - 1] > 1e-4 * sv[0] and sv[k] < 1e-6 * sv[0]  # float32: 1e-8 here
    # the fields are those of the positions: phi @ coefficients(frame) rebuilds the output
    fused = m.fused_feature(frames, None)
    fields = m._node_fields() if kind == "gat" else m.mlp(m.node_pos)
    rebuilt = torch.einsum("ck,bkd->bcd", fields, m.basis_readout.coef(fused).reshape(12, k, 3))
    torch.testing.assert_close(y, rebuilt * m.disp_scale_mm)


@pytest.mark.parametrize("kind", ["gat", "mlp"])
def test_basis_readout_inference_cache_follows_weight_changes(kind):
    kw = SMALL if kind == "gat" else dict(feat_dim=16, hidden=16, depth=3)
    m = build_model(kind, cage_dims=(3, 3, 3), readout="basis", basis=5, **kw)
    frames = torch.randn(2, 10, 10)
    with torch.no_grad():
        first = m.eval()(frames)
    torch.testing.assert_close(first, m(frames).detach())  # cached fields == the training path
    opt = torch.optim.SGD(m.parameters(), lr=0.1)
    m(frames).square().sum().backward()  # still in eval mode: nothing resets the cache but the key
    opt.step()  # changes the node network's weights in place
    with torch.inference_mode():
        after = m(frames)
    assert not torch.allclose(first, after)
    torch.testing.assert_close(after, m(frames))  # inference_mode: the cache was rebuilt
    with torch.enable_grad():
        torch.testing.assert_close(after, m(frames).detach())


def test_basis_readout_refuses_a_bad_field_count():
    for bad in (0, -3, 2.5, True):
        with pytest.raises(TactoflowError, match="must be a positive integer"):
            GATCageDeformer(cage_dims=(3, 3, 3), readout="basis", basis=bad, **SMALL)


def test_axis_embedding_is_the_double_angle():
    from tactoflow.learn.models import axis_embedding

    e = axis_embedding(torch.tensor([0.0, 45.0, 90.0, 180.0, -45.0]))
    torch.testing.assert_close(e, torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0]]),
                               atol=1e-6, rtol=0)


@pytest.mark.parametrize("kind", ["gat", "mlp", "direct"])
def test_axis_input_starts_axis_blind_then_depends_on_the_axis_alone(kind):
    """Zero-initialised FiLM: the untrained axis model is the axis-blind one with the same weights;
    once its FiLM weights move, the output depends on the axis, and a and a + 180 deg agree."""
    kw = dict(sensor_hw=(10, 10), feat_dim=16, hidden=32)
    if kind == "direct":
        kw.update(points=torch.rand(20, 3) * 20)
    else:
        kw.update(cage_dims=(3, 3, 3))
    if kind == "gat":
        kw.update(graph_dim=16, head_dim=16, readout="basis", basis=4)
    torch.manual_seed(0)
    blind = build_model(kind, **kw)
    torch.manual_seed(0)
    m = build_model(kind, axis_input=True, **kw)
    assert m.config()["axis_input"] is True and blind.config()["axis_input"] is False
    m.load_state_dict({**m.state_dict(), **blind.state_dict()})
    frames = torch.randn(3, 10, 10)
    axis = torch.tensor([0.0, 30.0, -60.0])
    torch.testing.assert_close(m(frames, None, axis), blind(frames))
    with torch.no_grad():
        m.axis_film.weight.normal_()
    y = m(frames, None, axis)
    assert (y - blind(frames)).abs().max() > 1e-2
    torch.testing.assert_close(m(frames, None, axis + 180.0), y, atol=1e-5, rtol=1e-4)
    assert (m(frames, None, axis + 90.0) - y).abs().max() > 1e-2
    y.square().sum().backward()
    assert m.axis_film.weight.grad.abs().sum() > 0  # trainable
    with torch.inference_mode():  # the inference paths see the axis too
        torch.testing.assert_close(m.eval()(frames, None, axis), y.detach(), atol=1e-5, rtol=1e-4)


def test_gat_every_path_carries_the_axis():
    m = GATCageDeformer(cage_dims=(3, 3, 3), axis_input=True, **SMALL)
    _randomise(m, seed=3)
    m.double()
    frames, axis = torch.randn(2, 10, 10, dtype=torch.float64), torch.tensor([10.0, 100.0], dtype=torch.float64)
    ref = m._forward_reference(frames, None, axis)
    for path in ("_forward_grid", "_forward_table"):
        torch.testing.assert_close(getattr(m, path)(frames, None, axis), ref, rtol=1e-9, atol=1e-9)
    assert (m._forward_reference(frames, None, axis + 45.0) - ref).abs().max() > 1e-3
    m.float().eval()  # the inference path is float32 only
    with torch.no_grad():
        _close(m._forward_fast(frames.float(), None, axis.float()), ref.float())


def test_axis_input_needs_the_axis_and_a_bool():
    m = MLPCageDeformer(cage_dims=(3, 3, 3), axis_input=True, feat_dim=16, hidden=32)
    with pytest.raises(TactoflowError, match="needs the body axis"):
        m(torch.randn(2, 10, 10))
    with pytest.raises(TactoflowError, match="axis has 3 entries for 2 frames"):
        m(torch.randn(2, 10, 10), None, torch.zeros(3))
    with pytest.raises(TactoflowError, match="must be true or false"):
        MLPCageDeformer(cage_dims=(3, 3, 3), axis_input="yes")
    # an axis-blind model ignores an axis it is given (old checkpoints keep their call signature)
    blind = MLPCageDeformer(cage_dims=(3, 3, 3), feat_dim=16, hidden=32)
    x = torch.randn(2, 10, 10)
    torch.testing.assert_close(blind(x, None, torch.zeros(2)), blind(x))


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs 2 cores to tell 1 thread from all of them")
def test_cpu_gat_kernel_keeps_the_thread_count_it_was_given():
    """numba's OpenMP pool, started by the first message-passing call of a process, reset the
    process's OpenMP thread count, so a stage's `threads: 1` ran torch (and the kernel) on every
    core after the first frame. A fresh interpreter, as a pipeline process starts."""
    code = (
        "import torch, numba\n"
        "torch.set_num_threads(1)\n"
        "from tactoflow.learn.models import GATCageDeformer\n"
        "m = GATCageDeformer(cage_dims=(5, 5, 5), hidden=16, heads=2, feat_dim=16, graph_dim=8, head_dim=8).eval()\n"
        "with torch.inference_mode():\n"
        "    m(torch.randn(1, 10, 10))\n"
        "print(torch.get_num_threads(), numba.get_num_threads())\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["1", "1"], proc.stdout
