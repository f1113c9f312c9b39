"""Sensor-to-deformation networks: the paper's GAT cage deformer and its two ablations.

All three share one encoder and one call signature (paper, "Graph Attention Cage
Deformer"; ablations in "GAT vs. MLP for Cage Regression" and "w/o Cage")::

    model(frames,  # [B, H, W] float32, per-channel normalised resistance
          t=None,  # [B] float32 time input, see TIME_MODES; ignored when time_mode="off"
          axis=None)  # [B] float32 body axis, deg from the patch's u axis; needed with axis_input
    -> [B, C, 3] cage node displacements in mm    (GATCageDeformer, MLPCageDeformer)
    -> [B, N, 3] Gaussian-centre displacements in mm  (DirectRegressor)

Each model stores its own input normalisation (``frame_mean``/``frame_std`` [H, W]) and
output scale (``disp_scale_mm``), so a deformer stage feeds raw normalised frames and
gets millimetres back. Node ordering for a cage grid is C order over (ix, iy, iz):
node ``(ix * ny + iy) * nz + iz`` (``numpy.meshgrid(..., indexing="ij")``).
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
import warnings
from typing import Literal, get_args

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch_geometric.nn import GATConv, GraphConv

from tactoflow.errors import TactoflowError

TimeMode = Literal["off", "normalised", "phase"]
TIME_MODES: tuple[str, ...] = get_args(TimeMode)
"""How the time input ``t`` [B] is read.

- ``"off"``: no time input; ``t`` is ignored. The only mode that needs nothing but the frame,
  and so the safe default for live pipelines.
- ``"normalised"`` (paper): ``t`` in [0, 1] is the frame's time within its sequence divided by
  the sequence duration; six bands ``sin/cos(pi * 2**k * t)``, k = 0..5. Needs the sequence
  length, which a live pipeline does not know.
- ``"phase"``: ``t`` in [0, 1) is a running phase ``(elapsed_s / period_s) mod 1``, computable
  live from a clock; six periodic harmonics ``sin/cos(2 pi k t)``, k = 1..6, so the embedding
  is continuous where the phase wraps.
"""
TIME_BANDS = 6
MODEL_KINDS: tuple[str, ...] = ("gat", "mlp", "direct")


def _remove_pyg_template_files() -> None:
    """Delete the temp files PyG leaves behind once their modules are loaded.

    PyG generates each message-passing class's ``propagate`` / ``edge_updater`` as a module
    written to ``$TMPDIR/<module name>_<random>.py`` (``torch_geometric.template``, with
    ``delete=False``) and never removes it: every process that builds a GAT deformer left
    three files behind. They are imported by the time the layer exists and only this
    process's own modules are touched, so a concurrent process keeps its files.
    """
    tmp = os.path.realpath(tempfile.gettempdir())
    for name, mod in list(sys.modules.items()):
        path = getattr(mod, "__file__", None) if name.startswith("torch_geometric.") else None
        if (path and path.endswith(".py") and os.path.basename(path).startswith(name + "_")
                and os.path.dirname(os.path.realpath(path)) == tmp):
            try:
                os.unlink(path)
            except OSError:
                pass


def check_time_mode(time_mode: str) -> None:
    if time_mode not in TIME_MODES:
        raise TactoflowError(
            f"time_mode {time_mode!r} is not one of {', '.join(TIME_MODES)}; "
            'use "off" for live pipelines, "normalised" as in the paper'
        )


def time_embedding(t: Tensor, time_mode: str) -> Tensor:  # t [B] -> [B, 2 * TIME_BANDS]
    """Six-band sinusoidal embedding of the time input (paper, "Graph Attention Cage Deformer")."""
    check_time_mode(time_mode)
    if time_mode == "normalised":
        freqs = math.pi * 2.0 ** torch.arange(TIME_BANDS, dtype=t.dtype, device=t.device)  # [6]
    elif time_mode == "phase":
        freqs = 2.0 * math.pi * torch.arange(1, TIME_BANDS + 1, dtype=t.dtype, device=t.device)
    else:
        return t.new_zeros((t.shape[0], 0))
    ang = t[:, None] * freqs  # [B, 6]
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)  # [B, 12]


def axis_embedding(axis_deg: Tensor) -> Tensor:  # [B] deg -> [B, 2]
    """The body axis as (cos 2a, sin 2a): an axis, not a direction (a and a + 180 deg are one).

    A bend along a direction d = (cos a, sin a) of curvature k displaces the patch's normal by
    k/2 (d.x)^2 = k/4 [|x|^2 + cos 2a (x^2 - y^2) + sin 2a 2xy], and a twist about d by
    tau [cos 2a xy - sin 2a (x^2 - y^2) / 2]: both are linear in (1, cos 2a, sin 2a), so a
    feature modulated linearly by this embedding (FiLM) can write them exactly.
    """
    a = torch.deg2rad(axis_deg) * 2.0
    return torch.stack([torch.cos(a), torch.sin(a)], dim=-1)


def time_dim(time_mode: str) -> int:
    check_time_mode(time_mode)
    return 0 if time_mode == "off" else 2 * TIME_BANDS


def grid_node_positions(nx: int, ny: int, nz: int) -> Tensor:  # -> [C, 3]
    """Canonical node positions of a regular nx x ny x nz cage, normalised to [-1, 1]^3."""
    axes = [torch.linspace(-1.0, 1.0, n) if n > 1 else torch.zeros(1) for n in (nx, ny, nz)]
    gx, gy, gz = torch.meshgrid(*axes, indexing="ij")
    return torch.stack([gx, gy, gz], dim=-1).reshape(-1, 3)


def grid_edge_index(nx: int, ny: int, nz: int) -> Tensor:  # -> [2, E] int64
    """Directed 6-neighbour edges of a regular grid, both directions, C-order node ids.

    E = 2 * ((nx-1) ny nz + nx (ny-1) nz + nx ny (nz-1)); 18 900 for 15^3.
    """
    for n in (nx, ny, nz):
        if n < 1:
            raise TactoflowError(f"cage dims {(nx, ny, nz)} must all be >= 1")
    ids = torch.arange(nx * ny * nz).reshape(nx, ny, nz)
    src, dst = [], []
    for a, b in (
        (ids[:-1, :, :], ids[1:, :, :]),
        (ids[:, :-1, :], ids[:, 1:, :]),
        (ids[:, :, :-1], ids[:, :, 1:]),
    ):
        src += [a.reshape(-1), b.reshape(-1)]
        dst += [b.reshape(-1), a.reshape(-1)]
    return torch.stack([torch.cat(src), torch.cat(dst)]).long()


def normalise_points(points: Tensor) -> Tensor:  # [N, 3] mm -> [N, 3] in [-1, 1]
    """Map points into [-1, 1]^3 by their bounding box (each axis on its own)."""
    lo = points.min(dim=0).values
    hi = points.max(dim=0).values
    span = torch.where(hi - lo > 0, hi - lo, torch.ones_like(hi))
    return 2.0 * (points - lo) / span - 1.0


class SensorEncoder(nn.Module):
    """Lightweight CNN: [B, 1, H, W] -> [B, feat_dim] (paper, "Graph Attention Cage Deformer").

    Three 3x3 convolutions keep the taxel layout (where the patch is pressed matters),
    an adaptive 4x4 pool makes it work for any tiled H x W, a linear layer maps to the feature.
    """

    def __init__(self, feat_dim: int = 128, channels: tuple[int, int, int] = (16, 32, 64)) -> None:
        super().__init__()
        c1, c2, c3 = channels
        self.convs = nn.Sequential(
            nn.Conv2d(1, c1, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(c1, c2, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(c2, c3, 3, padding=1),
            nn.ReLU(),
            nn.AdaptiveAvgPool2d((4, 4)),
        )
        self.fc = nn.Linear(c3 * 16, feat_dim)
        self.feat_dim = feat_dim

    def forward(self, x: Tensor) -> Tensor:  # [B, 1, H, W] -> [B, feat_dim]
        return F.relu(self.fc(self.convs(x).flatten(1)))


class _Deformer(nn.Module):
    """Shared parts: normalisation buffers, encoder, time embedding, input checks."""

    kind: str = ""

    def __init__(
        self,
        *,
        sensor_hw: tuple[int, int],
        time_mode: str = "off",
        axis_input: bool = False,
        feat_dim: int = 128,
        frame_mean: Tensor | None = None,  # [H, W]
        frame_std: Tensor | None = None,  # [H, W]
        disp_scale_mm: float = 1.0,
    ) -> None:
        super().__init__()
        check_time_mode(time_mode)
        if not isinstance(axis_input, bool):
            raise TactoflowError(f"axis_input={axis_input!r} must be true or false")
        h, w = (int(v) for v in sensor_hw)
        self.sensor_hw = (h, w)
        self.time_mode = time_mode
        self.encoder = SensorEncoder(feat_dim)
        # axis_input: the feature is modulated by the body axis (FiLM, see axis_embedding);
        # zero-initialised, so training starts from the axis-blind network
        self.axis_film = nn.Linear(2, 2 * feat_dim) if axis_input else None
        if self.axis_film is not None:
            nn.init.zeros_(self.axis_film.weight)
            nn.init.zeros_(self.axis_film.bias)
        self.fused_dim = feat_dim + time_dim(time_mode)
        mean = torch.zeros(h, w) if frame_mean is None else torch.as_tensor(frame_mean).float()
        std = torch.ones(h, w) if frame_std is None else torch.as_tensor(frame_std).float()
        if mean.shape != (h, w) or std.shape != (h, w):
            raise TactoflowError(
                f"frame_mean/frame_std have shapes {tuple(mean.shape)}/{tuple(std.shape)}, "
                f"expected the sensor grid {(h, w)}"
            )
        # Non-persistent: the checkpoint keeps them in its JSON config, not in the weights.
        self.register_buffer("frame_mean", mean, persistent=False)
        self.register_buffer("frame_std", std.clamp_min(1e-6), persistent=False)
        self.disp_scale_mm = float(disp_scale_mm)

    @property
    def axis_input(self) -> bool:
        """Whether the model takes the body axis (``axis_input=True`` at construction)."""
        return self.axis_film is not None

    def set_normalisation(self, frame_mean: Tensor, frame_std: Tensor, disp_scale_mm: float) -> None:
        """Set input statistics [H, W] and output scale (mm), e.g. from the training set."""
        self.frame_mean.copy_(torch.as_tensor(frame_mean, dtype=torch.float32))
        self.frame_std.copy_(torch.as_tensor(frame_std, dtype=torch.float32).clamp_min(1e-6))
        self.disp_scale_mm = float(disp_scale_mm)

    def fused_feature(self, frames: Tensor, t: Tensor | None, axis: Tensor | None = None) -> Tensor:  # [B, fused_dim]
        """Encoder feature (modulated by the body axis for ``axis_input``) concatenated with the time embedding."""
        if frames.ndim != 3 or tuple(frames.shape[1:]) != self.sensor_hw:
            raise TactoflowError(
                f"frames have shape {tuple(frames.shape)}, expected [B, {self.sensor_hw[0]}, "
                f"{self.sensor_hw[1]}] for this model's sensor grid"
            )
        x = (frames - self.frame_mean) / self.frame_std  # [B, H, W]
        feat = self.encoder(x[:, None])  # [B, feat_dim]
        if self.axis_film is not None:
            if axis is None:
                raise TactoflowError(
                    "model was trained with axis_input and needs the body axis [B] (deg from the patch's u "
                    "axis); pass it (deformer stages: params.body_axis_deg) or use a checkpoint without axis_input"
                )
            axis = torch.as_tensor(axis, dtype=feat.dtype, device=feat.device).reshape(-1)
            if axis.shape[0] != frames.shape[0]:
                raise TactoflowError(f"axis has {axis.shape[0]} entries for {frames.shape[0]} frames")
            g, b = self.axis_film(axis_embedding(axis)).chunk(2, dim=-1)
            feat = feat * (1.0 + g) + b
        if self.time_mode == "off":
            return feat
        if t is None:
            raise TactoflowError(
                f'model was trained with time_mode="{self.time_mode}" and needs t [B]; pass it '
                'or use a checkpoint trained with time_mode="off"'
            )
        t = torch.as_tensor(t, dtype=feat.dtype, device=feat.device).reshape(-1)
        if t.shape[0] != frames.shape[0]:
            raise TactoflowError(f"t has {t.shape[0]} entries for {frames.shape[0]} frames")
        return torch.cat([feat, time_embedding(t, self.time_mode)], dim=-1)

    def config(self) -> dict:
        """JSON-serialisable constructor arguments (everything but tensors in the weights)."""
        raise NotImplementedError


def _mlp(dims: list[int], act: str = "elu") -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.ELU() if act == "elu" else nn.ReLU())
    return nn.Sequential(*layers)


READOUTS = ("mlp", "modulated", "basis")


def _check_readout(readout: str, basis: int) -> str:
    if readout not in READOUTS:
        raise TactoflowError(f"readout {readout!r} is not one of {', '.join(map(repr, READOUTS))}")
    if readout == "basis" and (isinstance(basis, bool) or not isinstance(basis, int) or basis < 1):
        raise TactoflowError(f"basis={basis!r} must be a positive integer (the number of node fields)")
    return readout


class _BasisReadout(nn.Module):
    """``readout: basis``: the node network sees node positions only and gives K fields per
    node, phi [C, K]; the frame's fused feature f gives their coefficients, A(f) [K, 3];
    offset_i = phi_i^T A(f). The fields do not depend on the frame, so training runs the node
    network once per batch (not once per frame) and inference caches phi: a frame costs the
    encoder and one [C, K] x [K, 3] product. :meth:`phi` runs the owner's node network
    ``fields`` and caches its output while gradients are off and ``params`` are unchanged."""

    def __init__(self, fused_dim: int, basis: int) -> None:
        super().__init__()
        self.coef = nn.Linear(fused_dim, basis * 3)
        self.basis = basis
        self._cache: tuple | None = None

    def phi(self, fields, params: list[Tensor]) -> Tensor:  # fields() -> [C, K]
        if torch.is_grad_enabled():
            return fields()
        key = tuple((p.data_ptr(), p._version, p.device, p.dtype) for p in params)
        if self._cache is None or self._cache[0] != key:
            with torch.autocast(params[0].device.type, enabled=False):
                self._cache = (key, fields().detach())
        return self._cache[1]

    def train(self, mode: bool = True):  # noqa: D102 - drops the eval-time cache
        self._cache = None
        return super().train(mode)

    def forward(self, phi: Tensor, fused: Tensor) -> Tensor:  # [C, K], [B, F] -> [B, C, 3]
        with torch.autocast(phi.device.type, enabled=False):  # a few MACs a node: float32 always
            a = self.coef(fused.float()).reshape(-1, self.basis, 3)  # [B, K, 3]
            return torch.einsum("ck,bkd->bcd", phi.float(), a)


def _modulation(fused_dim: int, head_dim: int) -> nn.Linear:
    """Per-frame weights [head_dim x 3] and bias [3] of the head's output layer, from the fused
    feature; zero-initialised, so training starts from the plain MLP head."""
    lin = nn.Linear(fused_dim, head_dim * 3 + 3)
    nn.init.zeros_(lin.weight)
    nn.init.zeros_(lin.bias)
    return lin


def _readout(head: nn.Sequential, mod: nn.Linear | None, h: Tensor, fused: Tensor) -> Tensor:
    """The per-node head on node features h [B, C, D] -> [B, C, 3].

    ``mlp`` (paper): the same MLP on every node. ``modulated``: the output layer's weights get a
    per-frame correction predicted from the frame's feature, out_i = (W + dW(f))^T phi(h_i) +
    b + db(f), phi the head's hidden layer. The node input [position, feature] enters the GAT
    additively, so a plain head has to build position x feature products out of its
    nonlinearities; with the modulation a frame scales node-wise basis fields directly (a
    low-rank, bilinear readout: the cage labels of the rig are ~90 % four such fields)."""
    if mod is None:
        return head(h)
    phi = head[:-1](h)  # [B, C, head_dim]
    last = head[-1]
    m = mod(fused)  # [B, head_dim * 3 + 3]
    d = last.in_features
    w = last.weight.T[None] + m[:, : d * 3].reshape(-1, d, 3)  # [B, head_dim, 3]
    return torch.einsum("bcd,bdk->bck", phi, w) + (last.bias + m[:, d * 3 :])[:, None, :]


class GATCageDeformer(_Deformer):
    """The paper's deformer: CNN feature -> 2 x GATConv (4 heads) -> GraphConv -> MLP -> [C, 3].

    Node input = [normalised canonical node position (3), fused feature]; with
    ``readout="basis"`` the node input is the position alone and the head gives K fields that
    the frame's coefficients combine (:class:`_BasisReadout`). ``hidden`` is the
    concatenated width of the GAT layers (4 heads x hidden/4 per head), so the paper's
    "256 hidden units" keeps each layer 256 wide.

    ``forward`` runs the PyTorch Geometric layers themselves (used for training and whenever
    gradients are on). Under ``torch.no_grad``/``torch.inference_mode`` it takes
    :meth:`_forward_fast`, the same arithmetic on the same parameters with a fixed
    neighbour table instead of scatter ops and the first layer's per-node projection
    precomputed; :meth:`_forward_reference` is the PyG twin the tests compare it with.
    """

    kind = "gat"

    def __init__(
        self,
        *,
        cage_dims: tuple[int, int, int],
        sensor_hw: tuple[int, int] = (10, 10),
        time_mode: str = "off",
        axis_input: bool = False,
        feat_dim: int = 128,
        hidden: int = 256,
        heads: int = 4,
        graph_dim: int = 64,
        head_dim: int = 64,
        act: str = "relu",
        readout: str = "mlp",
        basis: int = 16,
        edge_index: Tensor | None = None,  # [2, E]; default grid_edge_index(*cage_dims)
        node_pos: Tensor | None = None,  # [C, 3] canonical positions; default the unit grid
        frame_mean: Tensor | None = None,
        frame_std: Tensor | None = None,
        disp_scale_mm: float = 1.0,
    ) -> None:
        super().__init__(
            sensor_hw=sensor_hw,
            time_mode=time_mode,
            axis_input=axis_input,
            feat_dim=feat_dim,
            frame_mean=frame_mean,
            frame_std=frame_std,
            disp_scale_mm=disp_scale_mm,
        )
        if hidden % heads:
            raise TactoflowError(f"hidden={hidden} is not divisible by heads={heads}")
        self.cage_dims = tuple(int(v) for v in cage_dims)
        c = math.prod(self.cage_dims)
        if act not in ("relu", "elu"):
            raise TactoflowError(f'act {act!r} is not one of "relu", "elu"')
        self.hidden, self.heads, self.graph_dim, self.head_dim = hidden, heads, graph_dim, head_dim
        self.act = act
        ei = grid_edge_index(*self.cage_dims) if edge_index is None else torch.as_tensor(edge_index)
        pos = grid_node_positions(*self.cage_dims) if node_pos is None else normalise_points(
            torch.as_tensor(node_pos, dtype=torch.float32)
        )
        if pos.shape != (c, 3):
            raise TactoflowError(f"node_pos has shape {tuple(pos.shape)}, expected ({c}, 3)")
        if ei.ndim != 2 or ei.shape[0] != 2 or (ei.numel() and (ei.min() < 0 or ei.max() >= c)):
            raise TactoflowError(f"edge_index must be [2, E] with node ids in [0, {c}); got {tuple(ei.shape)}")
        self.register_buffer("edge_index", ei.long())
        # the default 6-neighbour grid lets training use shifted views instead of gathers
        self._is_grid = bool(torch.equal(ei.long().cpu(), grid_edge_index(*self.cage_dims)))
        self.register_buffer("node_pos", pos)
        per_head = hidden // heads
        self.readout = _check_readout(readout, basis)
        self.basis = int(basis)
        is_basis = readout == "basis"
        # basis readout: the graph layers see positions only, the frame enters through the coefficients
        self.gat1 = GATConv(3 if is_basis else 3 + self.fused_dim, per_head, heads=heads)
        self.gat2 = GATConv(hidden, per_head, heads=heads)
        self.gconv = GraphConv(hidden, graph_dim)
        _remove_pyg_template_files()
        self.head = _mlp([graph_dim, head_dim, self.basis if is_basis else 3], act)
        self.head_mod = _modulation(self.fused_dim, head_dim) if readout == "modulated" else None
        self.basis_readout = _BasisReadout(self.fused_dim, self.basis) if is_basis else None
        self._tab: dict[str, Tensor] | None = None
        self._fast_cache: tuple | None = None
        self.use_fast = True
        #: with gradients on: "pyg" runs the PyG layers, "fast" their differentiable twins
        #: (:meth:`_forward_grid` on the regular grid, else :meth:`_forward_table`), ~10% (hidden 64)
        #: to 2x (hidden 256) cheaper per training step on the CPU
        self.train_path = "pyg"

    @property
    def n_nodes(self) -> int:
        return self.node_pos.shape[0]

    def config(self) -> dict:
        return {
            "cage_dims": list(self.cage_dims),
            "sensor_hw": list(self.sensor_hw),
            "time_mode": self.time_mode,
            "axis_input": self.axis_input,
            "feat_dim": self.encoder.feat_dim,
            "hidden": self.hidden,
            "heads": self.heads,
            "graph_dim": self.graph_dim,
            "head_dim": self.head_dim,
            "act": self.act,
            "readout": self.readout,
            "basis": self.basis,
        }

    def _node_fields(self) -> Tensor:  # readout "basis": the K node fields [C, K], one graph
        ei = self.edge_index
        h = self._act(self.gat1(self.node_pos, ei))
        h = self._act(self.gat2(h, ei))
        h = self._act(self.gconv(h, ei))
        return self.head(h)

    def _read(self, h: Tensor, fused: Tensor) -> Tensor:  # [B, C, graph_dim], [B, F] -> [B, C, 3]
        return _readout(self.head, self.head_mod, h, fused)

    def forward(self, frames: Tensor, t: Tensor | None = None,
                axis: Tensor | None = None) -> Tensor:  # [B,H,W] -> [B,C,3] mm
        if self.basis_readout is not None:  # every path: the fields are one graph's, not per frame
            fused = self.fused_feature(frames, t, axis)
            params = [*self.gat1.parameters(), *self.gat2.parameters(), *self.gconv.parameters(), *self.head.parameters()]
            return self.basis_readout(self.basis_readout.phi(self._node_fields, params), fused) * self.disp_scale_mm
        if self.use_fast and not torch.is_grad_enabled():
            return self._forward_fast(frames, t, axis)
        if self.train_path == "fast":  # opt-in (TrainConfig.gat_path): the PyG twins below
            return self._forward_grid(frames, t, axis) if self._is_grid else self._forward_table(frames, t, axis)
        return self._forward_reference(frames, t, axis)

    def train(self, mode: bool = True):  # noqa: D102 - drops the eval-time cache
        self._fast_cache = None
        return super().train(mode)

    def _forward_reference(self, frames: Tensor, t: Tensor | None = None, axis: Tensor | None = None) -> Tensor:
        """PyG path: the B graphs as one disjoint batch through GATConv/GraphConv."""
        fused = self.fused_feature(frames, t, axis)  # [B, F]
        b, c = fused.shape[0], self.n_nodes
        x = torch.cat(
            [self.node_pos.expand(b, c, 3), fused[:, None, :].expand(b, c, fused.shape[1])], dim=-1
        ).reshape(b * c, -1)  # [B*C, 3+F]
        offs = torch.arange(b, device=x.device).repeat_interleave(self.edge_index.shape[1]) * c
        ei = self.edge_index.repeat(1, b) + offs  # [2, B*E]
        h = self._act(self.gat1(x, ei))  # [B*C, hidden]
        h = self._act(self.gat2(h, ei))
        h = self._act(self.gconv(h, ei))  # [B*C, graph_dim]
        return self._read(h.reshape(b, c, -1), fused) * self.disp_scale_mm

    # ---- differentiable table path (training) ---------------------------------------------

    def _forward_table(self, frames: Tensor, t: Tensor | None = None,
                       axis: Tensor | None = None) -> Tensor:  # [B,H,W] -> [B,C,3] mm
        """Training path: the arithmetic of :meth:`_forward_reference`, batched on a fixed
        [C, K] neighbour table (gather + softmax + einsum) instead of PyG's scatter ops, and
        differentiable. Layer 1 uses the split W [pos_i; f] = P_i + W_f f of
        :meth:`_forward_fast`: the per-node half is shared by the batch. 2-4x faster than
        the PyG path on the CPU; tests compare outputs and gradients with it.
        """
        fused = self.fused_feature(frames, t, axis)  # [B, F]
        tab = self._tables()
        nbr, pad = tab["nbr"], tab["pad"]  # [C, K], [1, C, K]
        b, c, k = fused.shape[0], self.n_nodes, nbr.shape[1]
        hid, heads = self.hidden, self.heads
        d = hid // heads

        def logits_weight(conv: GATConv) -> Tensor:  # [hid + 2 heads, I]: lin, then W^T a_src, W^T a_dst
            wh = conv.lin.weight.reshape(heads, d, -1)  # [h, d, I]
            a_s = torch.einsum("hd,hdi->hi", conv.att_src.reshape(heads, d), wh)
            a_d = torch.einsum("hd,hdi->hi", conv.att_dst.reshape(heads, d), wh)
            return torch.cat([conv.lin.weight, a_s, a_d], dim=0)

        def attention(lg: Tensor, slope: float) -> Tensor:  # [B, C, 2h] -> alpha [B, C, K, h]
            s, q = lg[..., :heads], lg[..., heads:]  # source / target logits [B, C, h]
            e = s[:, nbr] + q[:, :, None, :]  # [B, C, K, h]
            e = F.leaky_relu(e, slope).masked_fill(pad[..., None], float("-inf"))
            return torch.softmax(e, dim=2)

        w1 = logits_weight(self.gat1)  # [hid + 2h, 3 + F]
        pos = self.node_pos @ w1[:, :3].T  # [C, hid + 2h]
        shift = fused @ w1[:, 3:].T  # [B, hid + 2h]
        alpha = attention(pos[None, :, hid:] + shift[:, None, hid:], self.gat1.negative_slope)
        pn = pos[:, :hid][nbr].reshape(c, k, heads, d)  # [C, K, h, d], shared by the batch
        h = torch.einsum("bckh,ckhd->bchd", alpha, pn).reshape(b, c, hid)
        h = self._act(h + (shift[:, :hid] + self.gat1.bias)[:, None])  # [B, C, hid]

        xw = h @ logits_weight(self.gat2).T  # [B, C, hid + 2h]
        alpha = attention(xw[..., hid:], self.gat2.negative_slope)
        xn = xw[:, :, :hid][:, nbr].reshape(b, c, k, heads, d)  # [B, C, K, h, d]
        h = self._act(torch.einsum("bckh,bckhd->bchd", alpha, xn).reshape(b, c, hid) + self.gat2.bias)

        g = self.gconv
        src, dst = self.edge_index  # GraphConv sums over the edges as given (explicit self loops too)
        agg = h.new_zeros(h.shape).index_add_(1, dst, h[:, src])  # [B, C, hid]
        h = self._act(g.lin_rel(agg) + g.lin_root(h))  # [B, C, graph_dim]
        return self._read(h, fused) * self.disp_scale_mm  # [B, C, 3]

    def _forward_grid(self, frames: Tensor, t: Tensor | None = None,
                      axis: Tensor | None = None) -> Tensor:  # [B,H,W] -> [B,C,3] mm
        """Training path for the regular 6-neighbour cage graph: :meth:`_forward_table` with the
        neighbour gathers replaced by the 6 shifted views of the zero-padded [nx, ny, nz]
        grid (node ``(ix * ny + iy) * nz + iz``), so forward and backward are dense slices
        and elementwise ops. Same arithmetic; tests compare it with the PyG path.
        """
        fused = self.fused_feature(frames, t, axis)  # [B, F]
        b, dims = fused.shape[0], self.cage_dims
        hid, heads = self.hidden, self.heads
        d = hid // heads
        valid = _grid_valid(dims, fused.device)  # [7, nx, ny, nz, 1]

        def logits_weight(conv: GATConv) -> Tensor:  # [hid + 2 heads, I]
            wh = conv.lin.weight.reshape(heads, d, -1)
            a_s = torch.einsum("hd,hdi->hi", conv.att_src.reshape(heads, d), wh)
            a_d = torch.einsum("hd,hdi->hi", conv.att_dst.reshape(heads, d), wh)
            return torch.cat([conv.lin.weight, a_s, a_d], dim=0)

        def attention(lg: Tensor, slope: float) -> Tensor:  # [B', C, 2h] -> alpha [7, B', nx, ny, nz, h]
            s = torch.stack(_grid_shifts(lg[..., :heads], dims))  # source logits of the 7 slots
            q = lg[..., heads:].reshape(lg.shape[0], *dims, heads)  # target logit
            e = F.leaky_relu(s + q, slope).masked_fill(~valid[:, None], float("-inf"))
            return torch.softmax(e, dim=0)

        def aggregate(alpha: Tensor, x: Tensor) -> Tensor:  # alpha [7,B,X,Y,Z,h], x [B', C, hid] -> [B, C, hid]
            out = None
            for a, xs in zip(alpha, _grid_shifts(x, dims)):
                term = a[..., None] * xs.reshape(*xs.shape[:4], heads, d)
                out = term if out is None else out + term
            return out.reshape(b, -1, hid)

        w1 = logits_weight(self.gat1)
        pos = self.node_pos @ w1[:, :3].T  # [C, hid + 2h]
        shift = fused @ w1[:, 3:].T  # [B, hid + 2h]
        alpha = attention(pos[None, :, hid:] + shift[:, None, hid:], self.gat1.negative_slope)
        h = self._act(aggregate(alpha, pos[None, :, :hid]) + (shift[:, :hid] + self.gat1.bias)[:, None])
        xw = h @ logits_weight(self.gat2).T  # [B, C, hid + 2h]
        alpha = attention(xw[..., hid:], self.gat2.negative_slope)
        h = self._act(aggregate(alpha, xw[..., :hid]) + self.gat2.bias)  # [B, C, hid]
        nbrs = _grid_shifts(h, dims)[1:]  # zero outside the grid: the sum is over real neighbours
        agg = torch.stack(nbrs).sum(0).reshape(b, -1, hid)
        g = self.gconv
        h = self._act(g.lin_rel(agg) + g.lin_root(h))  # [B, C, graph_dim]
        return self._read(h, fused) * self.disp_scale_mm  # [B, C, 3]

    # ---- fast inference path -------------------------------------------------------------

    def _fast_params(self) -> dict[str, Tensor]:
        """Weights rearranged for :meth:`_forward_fast`; rebuilt when any parameter changes.

        Attention logits are folded into the projections: for head h, (W x) . a_h = x . (W^T a_h),
        so appending the 2 x heads rows W^T a to W yields logits from the same matmul.
        """
        key = tuple((p._version, p.data_ptr()) for p in self.parameters()) + (
            self.node_pos._version,
            self.node_pos.device,
        )
        if self._fast_cache is not None and self._fast_cache[0] == key:
            return self._fast_cache[1]
        heads, d = self.heads, self.hidden // self.heads

        def with_logits(w: Tensor, conv: GATConv) -> Tensor:  # [hid, I] -> [hid + 2 heads, I]
            wh = w.reshape(heads, d, -1)  # [h, d, I]
            a_s = torch.einsum("hd,hdi->hi", conv.att_src.reshape(heads, d), wh)
            a_d = torch.einsum("hd,hdi->hi", conv.att_dst.reshape(heads, d), wh)
            return torch.cat([w, a_s, a_d], dim=0)

        with torch.no_grad():
            w1 = with_logits(self.gat1.lin.weight, self.gat1)  # [hid + 2h, 3 + F]
            pos = self.node_pos @ w1[:, :3].T  # [C, hid + 2h]
            w2 = with_logits(self.gat2.lin.weight, self.gat2).T  # [hid, hid + 2h]
            g = self.gconv
            wg = torch.cat([g.lin_root.weight, g.lin_rel.weight], 0).T.contiguous()  # [hid, 2 gd]
            hid = self.hidden
            fp = {
                "pos1": pos[:, :hid].contiguous(),  # [C, hid]: P = pos W_pos^T, static
                "pos1_att": pos[:, hid:].contiguous(),  # [C, 2h]: its logit parts
                "w1f": w1[:, 3:].T.contiguous(),  # [F, hid + 2h]
                "b1": self.gat1.bias.detach().clone(),
                "w2": w2[:, :hid].contiguous(),  # [hid, hid]
                "w2_att": w2[:, hid:].contiguous(),  # [hid, 2h]: logits stay float32
                "b2": self.gat2.bias.detach().clone(),
                "wg": wg,
                "bg": g.lin_rel.bias.detach().clone(),
                # bfloat16 copies of the two big projections, for precision="bfloat16"
                "w2_bf16": w2[:, :hid].contiguous().to(torch.bfloat16),
                "wg_bf16": wg.to(torch.bfloat16),
            }
        self._fast_cache = (key, fp)
        return fp

    def _forward_fast(self, frames: Tensor, t: Tensor | None = None, axis: Tensor | None = None) -> Tensor:
        """Inference path, same parameters and arithmetic as :meth:`_forward_reference`.

        Layer 1: the node input is [pos_i, f] with f shared by every node, so
        W [pos_i; f] = P_i + W_f f with P = pos W_pos^T precomputed once; attention weights
        sum to one, so sum_j a_ij (P_j + W_f f) = sum_j a_ij P_j + W_f f.
        Attention softmax runs on a fixed [C, K] neighbour table; aggregation is one sparse
        CSR matmul per layer with all heads interleaved (row c*heads + h), which needs no
        scatter and no permuted copies. GraphConv is one dense and one sparse matmul.
        """
        dev = frames.device.type
        # bf16 autocast (the deformer stage's precision="bfloat16"): the two dense projections
        # (layer 2 and GraphConv, ~80% of the multiply-adds) run as bf16 matmuls with float32
        # accumulation (AMX / AVX512-BF16 on the CPU); logits, softmax, aggregation, the
        # encoder and the head stay float32, so no autocast casts per call
        bf16 = torch.is_autocast_enabled(dev) and torch.get_autocast_dtype(dev) == torch.bfloat16
        with torch.autocast(dev, enabled=False):
            fused = self.fused_feature(frames, t, axis)  # [B, F]
            tab, fp = self._tables(), self._fast_params()
            hid, heads, gd = self.hidden, self.heads, self.graph_dim
            slope1, slope2 = self.gat1.negative_slope, self.gat2.negative_slope
            relu = self.act == "relu"
            shift = fused @ fp["w1f"]  # [B, hid + 2h]: W_f f and its logit parts
            outs = []
            for b in range(fused.shape[0]):
                sb = shift[b]
                h = _attend(fp["pos1"], fp["pos1_att"] + sb[hid:], heads, tab, slope1)  # [C, hid]
                h.add_(sb[:hid] + fp["b1"])
                h = h.relu_() if relu else F.elu(h)
                att = h @ fp["w2_att"]  # [C, 2h]
                lin = (h.to(torch.bfloat16) @ fp["w2_bf16"]).float() if bf16 else h @ fp["w2"]  # [C, hid]
                h = _attend(lin, att, heads, tab, slope2)
                h.add_(fp["b2"])
                h = h.relu_() if relu else F.elu(h)
                y = (h.to(torch.bfloat16) @ fp["wg_bf16"]).float() if bf16 else h @ fp["wg"]  # [C, 2 gd]
                h = torch.addmm(y[:, :gd], tab["adj"], y[:, gd:].contiguous())  # root + sum_j rel_j
                h.add_(fp["bg"])
                h = h.relu_() if relu else F.elu(h)
                outs.append(self._read(h[None], fused[b : b + 1])[0])  # [C, 3]
            return torch.stack(outs) * self.disp_scale_mm  # [B, C, 3]

    def _tables(self) -> dict[str, Tensor]:
        """Sparse structures of the cage graph, built once per device."""
        dev = self.edge_index.device
        if self._tab is None or self._tab["nbr"].device != dev:
            c, heads = self.n_nodes, self.heads
            nbr, mask = _neighbour_table(self.edge_index.cpu(), c)  # [C, K]
            k = nbr.shape[1]
            # heads interleaved: row c*heads + h holds node c's neighbours j as columns j*heads + h
            hh = torch.arange(heads)[None, :, None]  # [1, h, 1]
            sel = mask[:, None, :].expand(c, heads, k)  # [C, h, K], row-major = CSR order
            col = (nbr[:, None, :] * heads + hh)[sel]
            # alpha is laid out [h, K, C] (softmax over K, vectorised along C): flat index (h * K + k) * C + c
            val_idx = ((hh * k + torch.arange(k)[None, None, :]) * c + torch.arange(c)[:, None, None])[sel]
            crow = torch.zeros(c * heads + 1, dtype=torch.long)
            crow[1:] = torch.cumsum(mask.sum(1).repeat_interleave(heads), 0)
            # GraphConv sum over neighbours (no self loop), unit weights
            src, dst = self.edge_index.cpu()
            with warnings.catch_warnings():  # "sparse CSR support is in beta", said once
                warnings.simplefilter("ignore", UserWarning)
                adj = torch.sparse_coo_tensor(
                    torch.stack([dst, src]), torch.ones(src.numel()), (c, c), check_invariants=False
                ).coalesce().to_sparse_csr()
            self._tab = {
                "nbr": nbr.to(dev),
                "pad": (~mask)[None].to(dev),  # [1, C, K]
                "nbr_t": nbr.T.contiguous().to(dev),  # [K, C]
                "pad_t": (~mask).T.contiguous()[None].to(dev),  # [1, K, C]
                "crow": crow.to(dev),
                "col": col.to(dev),
                "val_idx": val_idx.to(dev),
                "adj": adj.to(dev),
            }
            if dev.type == "cpu":  # numpy views for the numba message-passing kernel (_attend)
                self._tab.update(nbr_np=nbr.to(torch.int32).numpy(), valid_np=mask.numpy(),
                                 scratch_np=np.empty(tuple(nbr.shape), dtype=np.float32))
        return self._tab

    def _act(self, x: Tensor) -> Tensor:
        return F.elu(x) if self.act == "elu" else F.relu(x)


_GRID_DIRS = ((-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, -1), (0, 0, 1))


def _grid_shifts(x: Tensor, dims: tuple[int, int, int]) -> list[Tensor]:
    """x [B, C, F] on an (nx, ny, nz) grid -> 7 views [B, nx, ny, nz, F]: the node itself, then
    its -x, +x, -y, +y, -z, +z neighbour (zeros where the neighbour is outside the grid)."""
    nx, ny, nz = dims
    g = x.reshape(x.shape[0], nx, ny, nz, x.shape[-1])
    p = F.pad(g, (0, 0, 1, 1, 1, 1, 1, 1))  # [B, nx+2, ny+2, nz+2, F]
    return [g] + [p[:, 1 + a : 1 + a + nx, 1 + b : 1 + b + ny, 1 + c : 1 + c + nz] for a, b, c in _GRID_DIRS]


def _grid_valid(dims: tuple[int, int, int], device) -> Tensor:  # -> [7, nx, ny, nz, 1] bool
    """Which of the 7 slots of :func:`_grid_shifts` hold a real node."""
    ones = torch.ones(1, math.prod(dims), 1, device=device)
    return torch.stack(_grid_shifts(ones, dims))[:, 0] > 0


def _neighbour_table(edge_index: Tensor, c: int) -> tuple[Tensor, Tensor]:
    """Incoming neighbours of every node as a padded [C, 1+K] table, self loop in column 0.

    Mirrors GATConv's add_self_loops (existing self loops dropped, one added per node).
    """
    src, dst = edge_index
    keep = src != dst
    src, dst = src[keep], dst[keep]
    order = torch.argsort(dst * c + src)
    src, dst = src[order], dst[order]
    deg = torch.bincount(dst, minlength=c)
    k = int(deg.max()) if dst.numel() else 0
    start = torch.cumsum(deg, 0) - deg
    slot = torch.arange(dst.numel()) - start[dst]
    nbr = torch.arange(c)[:, None].repeat(1, 1 + k)  # padded slots point at the node itself
    mask = torch.zeros(c, 1 + k, dtype=torch.bool)
    mask[:, 0] = True
    nbr[dst, 1 + slot] = src
    mask[dst, 1 + slot] = True
    return nbr, mask


#: CPU inference runs GAT message passing as one numba kernel (tactoflow/learn/_gat_kernel.py);
#: False = the torch ops below (also what CUDA tensors always take)
USE_NUMBA_ATTEND = True


def _attend(
    lin: Tensor,  # [C, hid] lin(x), contiguous
    att: Tensor,  # [C, 2 heads]: source then target logit parts
    heads: int,
    tab: dict[str, Tensor],
    slope: float,
) -> Tensor:  # -> [C, hid], sum_j alpha_ij lin(x)_j (no bias)
    """GATConv message passing (self loops, LeakyReLU, softmax, no dropout) on the fixed graph, float32."""
    c, hid = lin.shape
    if USE_NUMBA_ATTEND and lin.device.type == "cpu":
        import numba

        from tactoflow.learn._gat_kernel import gat_aggregate

        out = torch.empty((c, hid), dtype=torch.float32)
        # the kernel runs on as many threads as torch was given (a stage's `threads`), and numba's
        # OpenMP pool resets the process's OpenMP thread count, which torch reads back: restore it
        n = torch.get_num_threads()
        numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
        gat_aggregate(lin.contiguous().numpy(), att.contiguous().numpy(), tab["nbr_np"], tab["valid_np"],
                      heads, np.float32(slope), tab["scratch_np"], out.numpy())
        if torch.get_num_threads() != n:
            torch.set_num_threads(n)
        return out
    lg = att.T  # [2h, C]
    s, q = lg[:heads], lg[heads:]  # [h, C] source / target logits
    # [h, K, C]: the softmax runs over K = 7 slots with C contiguous, which the CPU kernel
    # vectorises; over a last axis of 7 it was half of the whole forward
    e = s[:, tab["nbr_t"]]  # [h, K, C]
    e.add_(q[:, None, :])
    F.leaky_relu(e, slope, inplace=True)
    e.masked_fill_(tab["pad_t"], float("-inf"))
    alpha = torch.softmax(e, dim=1)  # [h, K, C]
    vals = alpha.reshape(-1)[tab["val_idx"]]  # CSR order (c, h, slot)
    a = torch.sparse_csr_tensor(tab["crow"], tab["col"], vals, (c * heads, c * heads), check_invariants=False)
    return (a @ lin.reshape(c * heads, hid // heads)).reshape(c, hid)


class MLPCageDeformer(_Deformer):
    """The "Cage + MLP" ablation: the same encoder, every node's offset predicted alone.

    offset_i = MLP([normalised node position_i, fused feature]); no message passing. With
    ``readout="basis"``: offset_i = MLP(position_i)^T A(fused feature), K fields per node.
    """

    kind = "mlp"

    def __init__(
        self,
        *,
        cage_dims: tuple[int, int, int],
        sensor_hw: tuple[int, int] = (10, 10),
        time_mode: str = "off",
        axis_input: bool = False,
        feat_dim: int = 128,
        hidden: int = 256,
        depth: int = 3,
        readout: str = "mlp",
        basis: int = 16,
        node_pos: Tensor | None = None,
        frame_mean: Tensor | None = None,
        frame_std: Tensor | None = None,
        disp_scale_mm: float = 1.0,
    ) -> None:
        super().__init__(
            sensor_hw=sensor_hw,
            time_mode=time_mode,
            axis_input=axis_input,
            feat_dim=feat_dim,
            frame_mean=frame_mean,
            frame_std=frame_std,
            disp_scale_mm=disp_scale_mm,
        )
        self.cage_dims = tuple(int(v) for v in cage_dims)
        c = math.prod(self.cage_dims)
        pos = grid_node_positions(*self.cage_dims) if node_pos is None else normalise_points(
            torch.as_tensor(node_pos, dtype=torch.float32)
        )
        if pos.shape != (c, 3):
            raise TactoflowError(f"node_pos has shape {tuple(pos.shape)}, expected ({c}, 3)")
        self.register_buffer("node_pos", pos)
        self.hidden, self.depth = hidden, depth
        self.readout = _check_readout(readout, basis)
        self.basis = int(basis)
        if readout == "basis":  # on positions alone: `depth` hidden layers of width `hidden`, K fields out
            if depth < 2:
                raise TactoflowError(f"MLP depth={depth} must be >= 2")
            self.mlp = _mlp([3] + [hidden] * depth + [self.basis])
            self.basis_readout = _BasisReadout(self.fused_dim, self.basis)
        else:
            self.mlp = _PointMLP(3, self.fused_dim, hidden, depth)
            self.basis_readout = None
        self.head_mod = _modulation(self.fused_dim, hidden) if readout == "modulated" else None

    @property
    def n_nodes(self) -> int:
        return self.node_pos.shape[0]

    def config(self) -> dict:
        return {
            "cage_dims": list(self.cage_dims),
            "sensor_hw": list(self.sensor_hw),
            "time_mode": self.time_mode,
            "axis_input": self.axis_input,
            "feat_dim": self.encoder.feat_dim,
            "hidden": self.hidden,
            "depth": self.depth,
            "readout": self.readout,
            "basis": self.basis,
        }

    def forward(self, frames: Tensor, t: Tensor | None = None, axis: Tensor | None = None) -> Tensor:  # -> [B, C, 3] mm
        fused = self.fused_feature(frames, t, axis)
        if self.basis_readout is not None:
            phi = self.basis_readout.phi(lambda: self.mlp(self.node_pos), list(self.mlp.parameters()))
            return self.basis_readout(phi, fused) * self.disp_scale_mm
        return self.mlp(self.node_pos, fused, self.head_mod) * self.disp_scale_mm


class _PointMLP(nn.Module):
    """MLP over [point (P), feature (F)] for every point; first layer split as W_p p + W_f f.

    The split is exact (a linear layer of a concatenation) and lets the point half be cached
    at inference, so the per-frame cost is the hidden layers only.
    """

    def __init__(self, point_dim: int, fused_dim: int, hidden: int, depth: int) -> None:
        super().__init__()
        if depth < 2:
            raise TactoflowError(f"MLP depth={depth} must be >= 2")
        self.inp = nn.Linear(point_dim + fused_dim, hidden)
        self.rest = _mlp([hidden] * (depth - 1) + [3])
        self.point_dim = point_dim
        self._cache: tuple | None = None

    def _point_proj(self, pts: Tensor) -> Tensor:  # [N, P] -> [N, hidden]
        if torch.is_grad_enabled():
            return pts @ self.inp.weight[:, : self.point_dim].T
        w = self.inp.weight
        key = (id(pts), pts._version, w._version, w.device, w.dtype)
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, (pts @ w[:, : self.point_dim].T).detach())
        return self._cache[1]

    def train(self, mode: bool = True):  # noqa: D102
        self._cache = None
        return super().train(mode)

    def forward(self, pts: Tensor, fused: Tensor, mod: nn.Linear | None = None) -> Tensor:  # [N,P],[B,F] -> [B,N,3]
        wf = fused @ self.inp.weight[:, self.point_dim :].T + self.inp.bias  # [B, hidden]
        h = F.elu(self._point_proj(pts)[None] + wf[:, None])  # [B, N, hidden]
        return _readout(self.rest, mod, h, fused)


def fourier_features(x: Tensor, bands: int) -> Tensor:  # [N, 3] -> [N, 3 + 6 * bands]
    """x with sin/cos(pi 2^k x), k < bands: lets a point MLP resolve fine position detail."""
    if bands == 0:
        return x
    freqs = math.pi * 2.0 ** torch.arange(bands, dtype=x.dtype, device=x.device)  # [bands]
    ang = (x[..., None] * freqs).flatten(-2)  # [N, 3*bands]
    return torch.cat([x, torch.sin(ang), torch.cos(ang)], dim=-1)


class DirectRegressor(_Deformer):
    """The "w/o Cage" ablation: per-Gaussian displacement with no cage and no propagator.

    offset_j = MLP([Fourier features of the normalised canonical centre p_j, fused feature]),
    evaluated on the N centres given at construction (``points`` [N, 3], mm, kept in the
    checkpoint so the model is self-contained).
    """

    kind = "direct"

    def __init__(
        self,
        *,
        points: Tensor,  # [N, 3] canonical Gaussian centres, mm
        sensor_hw: tuple[int, int] = (10, 10),
        time_mode: str = "off",
        axis_input: bool = False,
        feat_dim: int = 128,
        hidden: int = 128,
        depth: int = 3,
        pos_bands: int = 4,
        frame_mean: Tensor | None = None,
        frame_std: Tensor | None = None,
        disp_scale_mm: float = 1.0,
    ) -> None:
        super().__init__(
            sensor_hw=sensor_hw,
            time_mode=time_mode,
            axis_input=axis_input,
            feat_dim=feat_dim,
            frame_mean=frame_mean,
            frame_std=frame_std,
            disp_scale_mm=disp_scale_mm,
        )
        points = torch.as_tensor(points, dtype=torch.float32)
        if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
            raise TactoflowError(f"points have shape {tuple(points.shape)}, expected [N, 3] with N >= 1")
        self.register_buffer("points", points)
        self.hidden, self.depth, self.pos_bands = hidden, depth, pos_bands
        self.mlp = _PointMLP(3 + 6 * pos_bands, self.fused_dim, hidden, depth)
        self.register_buffer("_pts_enc", fourier_features(normalise_points(points), pos_bands), persistent=False)

    @property
    def n_points(self) -> int:
        return self.points.shape[0]

    def set_points(self, points: Tensor) -> None:  # [M, 3] mm, in the frame of the trained points
        """Evaluate on other centres (a new object, zero-shot), encoded on the trained points' scale.

        The positional encoding keeps the bounding box of the points the network was trained
        on, so a centre means the same place in the cage frame whatever the new object is.
        """
        pts = torch.as_tensor(points, dtype=torch.float32, device=self.points.device)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
            raise TactoflowError(f"points have shape {tuple(pts.shape)}, expected [N, 3] with N >= 1")
        lo, hi = self.points.min(dim=0).values, self.points.max(dim=0).values
        span = torch.where(hi - lo > 0, hi - lo, torch.ones_like(hi))
        self._pts_enc = fourier_features(2.0 * (pts - lo) / span - 1.0, self.pos_bands)
        self.points = pts
        if hasattr(self.mlp, "train"):
            self.mlp.train(self.mlp.training)  # drop any cached projection of the old points

    def config(self) -> dict:
        return {
            "n_points": self.n_points,
            "sensor_hw": list(self.sensor_hw),
            "time_mode": self.time_mode,
            "axis_input": self.axis_input,
            "feat_dim": self.encoder.feat_dim,
            "hidden": self.hidden,
            "depth": self.depth,
            "pos_bands": self.pos_bands,
        }

    def forward(self, frames: Tensor, t: Tensor | None = None, axis: Tensor | None = None) -> Tensor:  # -> [B, N, 3] mm
        return self.mlp(self._pts_enc, self.fused_feature(frames, t, axis)) * self.disp_scale_mm


def build_model(kind: str, **kwargs) -> _Deformer:
    """Construct a model by kind ("gat" | "mlp" | "direct") from its config() keyword arguments."""
    classes = {"gat": GATCageDeformer, "mlp": MLPCageDeformer, "direct": DirectRegressor}
    if kind not in classes:
        raise TactoflowError(f"model kind {kind!r} is not one of {', '.join(classes)}")
    return classes[kind](**kwargs)
