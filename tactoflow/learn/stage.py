"""What the deformer plugins share: a stage that loads a checkpoint by path and runs it per frame.

``deformer_gat`` / ``deformer_mlp`` (cage displacement out) and ``deformer_direct``
(Gaussians out, no propagator) are thin subclasses in their own packages; this module
holds the parameters, the checkpoint and cage checks, the time input and the NaN policy
so the three behave alike. torch is imported in ``start()``, so listing plugins stays fast.

Time input (``tactoflow.learn.models.TIME_MODES``): the checkpoint decides. ``off`` needs
nothing. ``phase``: t = (elapsed / phase_period_s) mod 1. ``normalised``: t =
clip(elapsed / sequence_duration_s, 0, 1). ``elapsed`` is the frame's time minus the first
accepted frame's time (the stage's clock starts with its first frame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import ClassVar, Literal

import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.messages import CageDisplacement, GaussianState, TactileFrame
from tactoflow.stage import Kind, Port, Stage, param
from tactoflow.learn.strain import strain_features
from tactoflow.stages.propagators import cage_message


@dataclass(frozen=True, kw_only=True)
class DeformerParams:
    checkpoint: str = param(description="checkpoint from `tactoflow train`: NAME.safetensors, NAME.json or the stem NAME",
                             reads="checkpoint")
    cage: str = param("", "cage config .json/.yaml (`tactoflow cage`); empty = the cage stored in the checkpoint. "
                          "Its dims must match the checkpoint's", reads="file")
    device: Literal["auto", "cpu", "cuda"] = param("auto", "auto = CUDA when available, else CPU")
    threads: int = param(1, "torch CPU threads (1 is fastest beside other stages on a 2-core CPU)", minimum=1, maximum=256)
    precision: Literal["float32", "bfloat16"] = param(
        "float32", "bfloat16 autocast for the dense layers (CPUs with AMX/AVX512-BF16, CUDA); float32 = exact")
    sequence_duration_s: float = param(
        0.0, "time_mode 'normalised' checkpoints: t = elapsed / this (s); 0 = the training sequences' duration", minimum=0.0)
    phase_period_s: float = param(0.0, "time_mode 'phase' checkpoints: the phase period (s); 0 = the checkpoint's", minimum=0.0)
    body_axis_deg: float = param(
        0.0, "checkpoints trained with model.axis_input: the body's long axis in the patch frame, deg from the "
             "patch's rows (u) toward v; 0 = rows along the body, -45 for a patch turned 45 deg "
             "(`tactoflow sim --patch-angle 45`)", minimum=-180.0, maximum=180.0)
    cage_id: str = param("cage0", "cage id stamped on the output")
    ensemble: list[str] = param(
        [], "more checkpoints of the same kind, sensor grid, cage, time mode and axis input (e.g. other seeds of "
            "one config); the stage outputs the mean of all their predictions, at N x the inference cost",
        reads="checkpoint")


@dataclass(frozen=True, kw_only=True)
class CageDeformerParams(DeformerParams):
    strain_readout: str = param(
        "", "a strain readout from `tactoflow fit-strain` (NAME.safetensors / NAME.json / NAME): each output then "
            "also carries the bending and twist rates it reads from the frame at body_axis_deg, which the "
            "continuation propagator carries past the cage with strain: message. Empty: none",
        reads="checkpoint")


class CheckpointDeformer(Stage):
    """Base of the deformer stages: ``tactile`` TactileFrame in, one prediction per finite frame.

    Non-finite frames are rejected and counted (``rejected_nonfinite``); a prediction with
    non-finite values is dropped and counted (``rejected_nonfinite_output``). A frame of
    another H x W than the checkpoint's is an error naming both.
    """

    kind = Kind.DEFORMER
    model_kind: ClassVar[str] = ""
    inputs = (Port("tactile", TactileFrame.type_name, "calibrated, filtered tactile frame [H, W] (the checkpoint's grid)"),)
    Params = DeformerParams

    # -- start -------------------------------------------------------------------------
    def start(self, ctx) -> None:
        import torch

        from tactoflow.geometry.cage import Cage, load_cage
        from tactoflow.learn.checkpoint import load_checkpoint, read_config

        p = self.params
        self._torch = torch
        torch.set_num_threads(p.threads)
        if p.device == "cuda" and not torch.cuda.is_available():
            raise TactoflowError(f"{self.name}: device 'cuda' asked for but torch sees no CUDA device; use device: auto or cpu")
        dev = "cuda" if p.device == "cuda" or (p.device == "auto" and torch.cuda.is_available()) else "cpu"
        self._device = torch.device(dev)
        cfg = read_config(p.checkpoint)
        extra = cfg.get("extra") or {}
        if p.cage:
            self._cage = load_cage(p.cage)
        elif extra.get("cage"):
            self._cage = Cage.from_dict(extra["cage"], where=f"checkpoint {p.checkpoint} (extra.cage)")
        else:
            raise TactoflowError(f"{self.name}: checkpoint {p.checkpoint} stores no cage config; pass params.cage "
                                 "(the cage config it was trained on)")
        dims = None if self.model_kind == "direct" else tuple(int(s) for s in self._cage.shape)
        self._model, self._config = load_checkpoint(p.checkpoint, cage_dims=dims, kind=self.model_kind, device=self._device)
        trained_cage = self._cage  # the checkpoint's own cage, which ensemble members must share
        if p.cage and p.ensemble:  # params.cage replaced it
            trained_cage = Cage.from_dict(extra["cage"], where=p.checkpoint) if extra.get("cage") else None
        self._members = [self._model, *(self._load_member(path, dims, trained_cage) for path in p.ensemble)]
        self._hw = tuple(self._model.sensor_hw)
        self._time_mode = self._model.time_mode
        tinfo = extra.get("time") or {}
        self._period = p.phase_period_s or float(tinfo.get("phase_period_s") or 0.0)
        self._duration = p.sequence_duration_s or float(tinfo.get("sequence_duration_s") or 0.0)
        if self._time_mode == "phase" and self._period <= 0:
            raise TactoflowError(f"{self.name}: checkpoint {p.checkpoint} uses time_mode 'phase' but has no period; "
                                 "set params.phase_period_s")
        if self._time_mode == "normalised" and self._duration <= 0:
            raise TactoflowError(f"{self.name}: checkpoint {p.checkpoint} uses time_mode 'normalised'; set "
                                 "params.sequence_duration_s (a live pipeline knows no sequence length)")
        self._axis = None
        if getattr(self._model, "axis_input", False):
            self._axis = torch.tensor([p.body_axis_deg], dtype=torch.float32, device=self._device)
        elif p.body_axis_deg != 0.0 and not getattr(p, "strain_readout", ""):
            raise TactoflowError(f"{self.name}: checkpoint {p.checkpoint} was trained without axis_input and ignores "
                                 "the body axis; remove params.body_axis_deg or use a checkpoint trained with "
                                 "model.axis_input: true")
        self._strain, strain_note = None, ""
        if getattr(p, "strain_readout", ""):  # cage deformers only (CageDeformerParams)
            from tactoflow.learn.strain import StrainReadout

            readout = StrainReadout.load(p.strain_readout)
            if readout.sensor_hw != self._hw:
                raise TactoflowError(f"{self.name}: strain readout {p.strain_readout} was fitted on "
                                     f"{readout.sensor_hw[0]}x{readout.sensor_hw[1]} frames, checkpoint "
                                     f"{p.checkpoint} on {self._hw[0]}x{self._hw[1]}; fit one for this sensor grid")
            self._strain = readout.weights_at(p.body_axis_deg)  # [F + 1, 2]: body_axis_deg is fixed for the run
            self._strain_features = readout.features
            strain_note = readout.weak_rates(p.body_axis_deg)
        self._t0_ns: int | None = None
        self._autocast = p.precision == "bfloat16"
        self._start_extra(ctx)
        ctx.log(f"{self.name}: {self.model_kind} checkpoint {p.checkpoint} on {dev}, sensor "
                f"{self._hw[0]}x{self._hw[1]}, cage {'x'.join(map(str, self._cage.shape))}, time_mode {self._time_mode}"
                + (f", body axis {p.body_axis_deg:g} deg" if self._axis is not None else "")
                + (f", mean of {len(self._members)} checkpoints" if len(self._members) > 1 else "")
                + (f", strain readout {p.strain_readout}" if self._strain is not None else "")
                + (f" ({strain_note})" if strain_note else ""))

    def _load_member(self, path: str, dims, trained_cage):
        """One ``ensemble`` checkpoint, refused unless it answers the same input as ``checkpoint``
        (``trained_cage``: the cage stored in ``checkpoint``, or None)."""
        from tactoflow.geometry.cage import Cage
        from tactoflow.learn.checkpoint import load_checkpoint

        p = self.params
        main = self._model
        model, config = load_checkpoint(path, cage_dims=dims, sensor_hw=tuple(main.sensor_hw), kind=self.model_kind,
                                        device=self._device)
        for what, a, b in (("time_mode", model.time_mode, main.time_mode),
                           ("axis_input", bool(getattr(model, "axis_input", False)), bool(getattr(main, "axis_input", False)))):
            if a != b:
                raise TactoflowError(f"{self.name}: ensemble checkpoint {path} has {what} {a!r} but checkpoint "
                                     f"{p.checkpoint} has {b!r}; ensemble only checkpoints trained alike")
        cage = (config.get("extra") or {}).get("cage")
        if cage and trained_cage is not None and not Cage.from_dict(cage, where=path).same_nodes(trained_cage, atol=1e-4):
            raise TactoflowError(f"{self.name}: ensemble checkpoint {path} was trained on another cage than "
                                 f"{p.checkpoint}; ensemble only checkpoints trained on the same cage")
        return model

    def _start_extra(self, ctx) -> None:
        """Subclass hook after the model is loaded."""

    # -- per frame ---------------------------------------------------------------------
    def _time(self, time_ns: int) -> float | None:
        if self._time_mode == "off":
            return None
        if self._t0_ns is None:
            self._t0_ns = int(time_ns)
        elapsed = (int(time_ns) - self._t0_ns) * 1e-9
        if self._time_mode == "phase":
            return math.fmod(elapsed / self._period, 1.0) % 1.0
        return min(max(elapsed / self._duration, 0.0), 1.0)

    def predict(self, msg: TactileFrame, ctx) -> np.ndarray | None:
        """The model's output [C, 3] or [N, 3] (float32, mm, cage-local frame) or None (rejected)."""
        x = np.asarray(msg.values)
        if x.shape != self._hw:
            raise TactoflowError(
                f"{self.name}: tactile frame is {x.shape[0]}x{x.shape[1]} but checkpoint {self.params.checkpoint} "
                f"was trained on {self._hw[0]}x{self._hw[1]} frames; use a checkpoint for this sensor grid or retrain")
        if not np.all(np.isfinite(x)):
            ctx.count("rejected_nonfinite")
            return None
        torch = self._torch
        t = self._time(msg.time_ns)
        xt = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))[None].to(self._device)
        tt = None if t is None else torch.tensor([t], dtype=torch.float32, device=self._device)
        with torch.inference_mode(), torch.autocast(self._device.type, dtype=torch.bfloat16, enabled=self._autocast):
            outs = [m(xt, tt, self._axis)[0] for m in self._members]
            out = outs[0] if len(outs) == 1 else torch.stack([o.float() for o in outs]).mean(0)
        y = out.float().cpu().numpy()
        if not np.all(np.isfinite(y)):
            ctx.count("rejected_nonfinite_output")
            return None
        return y


class CageDeformerStage(CheckpointDeformer):
    """A deformer with ``cage`` CageDisplacement out (GAT and MLP)."""

    outputs = (Port("cage", CageDisplacement.type_name,
                    "cage node displacements [C, 3] mm in the cage's local frame, rest nodes and dims of the cage"),)
    Params = CageDeformerParams

    def process(self, port: str, msg: TactileFrame, ctx) -> None:
        d = self.predict(msg, ctx)
        if d is None:
            return
        strain = None
        if self._strain is not None:  # predict() passed the frame: its shape and values are checked
            strain = strain_features(np.asarray(msg.values, np.float64)[None], self._strain_features)[0] @ self._strain
        ctx.emit("cage", cage_message(self._cage, d, msg.time_ns, cage_id=self.params.cage_id, stale=bool(msg.stale),
                                      strain=strain))


@dataclass(frozen=True, kw_only=True)
class DirectParams(DeformerParams):
    object: str = param(description="the object's canonical Gaussians: the INRIA 3DGS .ply the checkpoint was trained on",
                        reads="file")
    object_units: Literal["mm", "m"] = param("mm", "units of the object PLY's coordinates")
    point_tolerance_mm: float = param(1e-2, "largest allowed difference between the PLY's Gaussians and the "
                                            "checkpoint's (both in the cage frame)", minimum=0.0)
    frame_id: str = param("object", "frame_id stamped on the output")
    retarget: bool = param(False, "evaluate the network on this object's Gaussians even if it was trained on "
                                  "another (zero-shot: the paper's w/o-Cage ablation on unseen robots)")


class DirectDeformerStage(CheckpointDeformer):
    """The "w/o Cage" deformer: per-Gaussian displacements, ``gaussians`` GaussianState out (no propagator)."""

    Params = DirectParams
    outputs = (Port("gaussians", GaussianState.type_name,
                    "deformed Gaussian centres [N, 3] world mm; in-process the full splat in .gaussians"),)

    def _start_extra(self, ctx) -> None:
        import torch

        from tactoflow.geometry.ply import read_ply

        p = self.params
        self._g = read_ply(p.object, units=p.object_units)
        self._base = np.ascontiguousarray(self._g.means, dtype=np.float32)  # [N, 3] world mm
        local = self._cage.to_local(self._g.means).astype(np.float32)
        for path, model in zip([p.checkpoint, *p.ensemble], self._members):
            trained = model.points.cpu().numpy()  # [N, 3] cage-local mm
            if p.retarget:
                if local.shape != trained.shape or not np.allclose(local, trained, atol=p.point_tolerance_mm):
                    model.set_points(torch.from_numpy(local))
                    ctx.log(f"retargeted {path} to {p.object}: {local.shape[0]} Gaussians (trained on {trained.shape[0]})")
                trained = local
            if local.shape != trained.shape:
                raise TactoflowError(f"{self.name}: {p.object} has {local.shape[0]} Gaussians but checkpoint "
                                     f"{path} predicts {trained.shape[0]}; use the object it was trained on")
            dev = float(np.abs(local - trained).max()) if len(local) else 0.0
            if dev > p.point_tolerance_mm:
                raise TactoflowError(f"{self.name}: {p.object}'s Gaussians differ from checkpoint {path}'s by up to "
                                     f"{dev:.3g} mm (another object or cage pose); use the object and cage it was trained on")
        self._rot_t = self._cage.rotation.T.astype(np.float32)  # local -> world for row vectors

    def process(self, port: str, msg: TactileFrame, ctx) -> None:
        d = self.predict(msg, ctx)
        if d is None:
            return
        means = self._base + d @ self._rot_t  # [N, 3] world mm
        ctx.emit("gaussians", GaussianState(time_ns=msg.time_ns, means=means, frame_id=self.params.frame_id,
                                            gaussians=replace(self._g, means=means)))

