"""The Rerun sink: the only module that imports rerun.

Logs every input topic to a Rerun recording, by message type: tactile maps as tensors
(with their mean as a scalar), rendered images as images, cage displacements as points
plus grid lines, Gaussian states as ``GaussianSplats3D`` (or points when only centres
travelled), and the node's per-stage rates, drops and latency as scalars. Output goes
to an ``.rrd`` file, a spawned viewer or a served gRPC stream; each entity is
rate-limited to ``max_hz`` and a served stream keeps at most ``memory_limit``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.messages import CageDisplacement, GaussianState, Image, RawFrame, TactileFrame
from tactoflow.stage import Kind, Stage, param


def cage_lines(nodes: np.ndarray, dims: tuple[int, int, int]) -> list[np.ndarray]:
    """Grid lines through the cage nodes [C, 3] (x-major order), one polyline per row."""
    nx, ny, nz = dims
    g = nodes.reshape(nx, ny, nz, 3)
    lines = [g[:, j, k] for j in range(ny) for k in range(nz)]
    lines += [g[i, :, k] for i in range(nx) for k in range(nz)]
    lines += [g[i, j, :] for i in range(nx) for j in range(ny)]
    return lines


class ScalarLog:
    """Named scalars per step into an .rrd file (training curves): ``log(row)`` for each epoch.

    ``row`` is a mapping with an integer ``step_key`` entry and float values for ``keys``;
    NaN and missing values are skipped. Existing ``history`` rows are replayed first (resume).
    """

    def __init__(self, path, history=(), *, app_id: str = "tactoflow-train", prefix: str = "train",
                 step_key: str = "epoch",
                 keys=("train_loss", "train_mse", "train_smooth", "val_loss", "val_mse", "val_rmse_mm", "lr")):
        import rerun as rr

        self._rr = rr
        self._rec = rr.RecordingStream(app_id)
        self._rec.save(str(path))
        self._prefix, self._step_key, self._keys = prefix, step_key, tuple(keys)
        for row in history:
            self(row)

    def __call__(self, row) -> None:
        import math

        self._rec.set_time(self._step_key, sequence=int(row[self._step_key]))
        for key in self._keys:
            v = row.get(key)
            if v is not None and not math.isnan(v):
                self._rec.log(f"{self._prefix}/{key}", self._rr.Scalars(float(v)))
        self._rec.flush()

    def close(self) -> None:
        self._rec.flush()
        self._rec.disconnect()


class RerunSink(Stage):
    name = "rerun"
    kind = Kind.SINK
    summary = "log sensor maps, stats, cage, Gaussians and renders to Rerun (.rrd file, viewer, or served stream)"
    dynamic_inputs = True

    @dataclass(frozen=True, kw_only=True)
    class Params:
        mode: Literal["rrd", "spawn", "serve", "off"] = param("rrd", "where the recording goes")
        path: str = param("tactoflow.rrd", "the .rrd file (mode rrd)")
        max_hz: float = param(30.0, "per-entity rate limit (Hz); 0 = log everything", live=True, minimum=0.0)
        memory_limit: str = param("512MiB", "memory kept by a spawned viewer or served stream")
        grpc_port: int = param(9876, "port of the viewer (spawn) or gRPC server (serve, loopback)", minimum=1, maximum=65535)
        application_id: str = param("tactoflow", "Rerun application id")
        stats_interval: float = param(1.0, "seconds between stage-stat scalars (0 = off)", minimum=0.0)

    def start(self, ctx) -> None:
        import rerun as rr

        self._rr = rr
        p = self.params
        self._rec = rr.RecordingStream(p.application_id)
        if p.mode == "rrd":
            folder = Path(p.path).resolve().parent
            if not folder.is_dir():
                raise TactoflowError(f"rerun: cannot write {p.path}: folder {folder} does not exist; create it first")
            try:
                self._rec.save(p.path)
            except RuntimeError as e:  # rerun's own: permissions, a full disk
                raise TactoflowError(f"rerun: cannot write {p.path}: {e}") from None
        elif p.mode == "spawn":
            rr.spawn(port=p.grpc_port, memory_limit=p.memory_limit, recording=self._rec)
        elif p.mode == "serve":
            url = rr.serve_grpc(grpc_port=p.grpc_port, server_memory_limit=p.memory_limit, recording=self._rec)
            ctx.log(f"rerun stream served at {url}; open it with `rerun --connect {url}`")
        self._topics = ctx.input_topics()
        self._last: dict[str, float] = {}
        self._last_stats = 0.0
        self._lines_logged: set[str] = set()

    def _due(self, entity: str) -> bool:
        if self.params.max_hz <= 0:
            return True
        now = time.monotonic()
        if now - self._last.get(entity, -1e9) < 1.0 / self.params.max_hz:
            return False
        self._last[entity] = now
        return True

    def process(self, port: str, msg, ctx) -> None:
        if self.params.mode == "off":
            return
        rr, rec = self._rr, self._rec
        topic = self._topics[port]
        entity = f"topics/{topic}"
        if not self._due(entity):
            ctx.count("rate_limited")
            return
        rec.set_time("time", timestamp=msg.time_ns * 1e-9)
        if isinstance(msg, RawFrame):
            rec.log(entity, rr.Tensor(msg.adc, dim_names=("row", "col")))
            rec.log(f"{entity}/mean_adc", rr.Scalars(float(msg.adc.mean())))
        elif isinstance(msg, TactileFrame):
            rec.log(entity, rr.Tensor(msg.values, dim_names=("row", "col")))
            rec.log(f"{entity}/mean", rr.Scalars(float(msg.values.mean())))
        elif isinstance(msg, Image):
            rec.log(entity, rr.Image(msg.rgb))
        elif isinstance(msg, CageDisplacement):
            deformed = msg.nodes + msg.displacement
            rec.log(f"{entity}/nodes", rr.Points3D(deformed, radii=0.3))
            rec.log(f"{entity}/lines", rr.LineStrips3D(cage_lines(deformed, msg.dims), radii=0.1))
        elif isinstance(msg, GaussianState):
            g = msg.gaussians
            if g is not None:
                rgb = np.clip(0.5 + 0.28209479 * g.sh[:, 0], 0, 1)
                rgba = np.concatenate([rgb, g.opacities[:, None]], axis=1)
                q = g.quats[:, [1, 2, 3, 0]]  # rerun wants xyzw
                rec.log(entity, rr.GaussianSplats3D(msg.means, scales=g.scales, quaternions=q,
                                                    colors=(rgba * 255).astype(np.uint8)))
            else:
                rec.log(entity, rr.Points3D(msg.means, radii=0.2))
        else:
            raise TactoflowError(f"rerun sink: no view for {type(msg).__name__} on topic '{topic}'")
        ctx.count("logged")
        self._log_stats(ctx)

    def _log_stats(self, ctx) -> None:
        node = getattr(ctx, "node", None)
        if node is None or self.params.stats_interval <= 0:
            return
        now = time.monotonic()
        if now - self._last_stats < self.params.stats_interval:
            return
        self._last_stats = now
        rr = self._rr
        for sid, s in node.stats()["stages"].items():
            self._rec.log(f"stats/{sid}/rate_hz", rr.Scalars(s["rate_hz"]))
            self._rec.log(f"stats/{sid}/dropped", rr.Scalars(float(s["dropped"])))
            if s["latency_p50_ms"] is not None:
                self._rec.log(f"stats/{sid}/latency_p50_ms", rr.Scalars(s["latency_p50_ms"]))

    def stop(self, ctx) -> None:
        rec = getattr(self, "_rec", None)
        if rec is not None:
            rec.flush()
            if self.params.mode == "rrd":
                rec.disconnect()


STAGES = (RerunSink,)
