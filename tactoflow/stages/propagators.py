"""Propagator stages: cage node displacements -> deformed Gaussians (paper, "Cage Representation
and Gaussian Binding", eq. 2).

One stage per method, all with the same ports and parameters, so swapping
``plugin: idw`` for ``plugin: trilinear`` (or ``boundary_rigid``) is the only change a
pipeline needs:

- ``idw``: the paper's inverse-distance weights over the k nearest cage nodes;
- ``trilinear``: trilinear interpolation in the cage grid (exact inside, clamped outside);
- ``boundary_rigid``: trilinear inside; outside, each Gaussian follows the rigid
  (``mode: rigid``) or affine (``mode: affine``) motion fitted at the nearest cage boundary;
- ``continuation``: IDW inside; along the body, the cage's curvature and twist continued
  at constant strain (``tactoflow.geometry.continuation``).

Convention: a ``CageDisplacement`` carries rest ``nodes`` and ``displacement`` in the
cage's LOCAL canonical frame (mm; x, y along the patch, z along the outward normal,
origin at the patch centre) and ``dims`` = the cage's (nx, ny, nz). The stage rotates the
displacements to world with the cage pose from the cage config, binds the object's
canonical Gaussians once in ``start()`` and emits a ``GaussianState`` per frame whose
``gaussians`` field carries the full deformed splat (in-process only).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.messages import CageDisplacement, GaussianState
from tactoflow.stage import Kind, Port, Stage, param

_INPUTS = (Port("cage", CageDisplacement.type_name,
                "cage node displacements [C, 3] mm in the cage's local frame, dims = the cage's (nx, ny, nz)"),)
_OUTPUTS = (Port("gaussians", GaussianState.type_name,
                 "deformed Gaussian centres [N, 3] world mm; in-process the full splat in .gaussians"),)


def cage_message(cage: Any, displacement: np.ndarray, time_ns: int, *, cage_id: str = "cage0",
                 stale: bool = False, strain: tuple[float, float] | None = None) -> CageDisplacement:
    """A ``CageDisplacement`` for ``cage`` from local-frame displacements [C, 3] mm (what a deformer emits);
    ``strain``: the (bending, twist) rates 1 / mm it also reads for the continuation propagator."""
    d = np.asarray(displacement, dtype=np.float32)
    if d.shape != (cage.n_nodes, 3):
        raise TactoflowError(f"cage displacement has shape {d.shape}, expected ({cage.n_nodes}, 3) for a {cage.shape} cage")
    return CageDisplacement(time_ns=int(time_ns), dims=tuple(int(s) for s in cage.shape),
                            nodes=cage.nodes_local.astype(np.float32), displacement=d, cage_id=cage_id, stale=stale,
                            strain=None if strain is None else (float(strain[0]), float(strain[1])))


@dataclass(frozen=True, kw_only=True)
class _CommonParams:
    object: str = param(description="the object's canonical Gaussians: an INRIA 3DGS .ply (`tactoflow init-object`)",
                         reads="file")
    object_units: Literal["mm", "m"] = param("mm", "units of the object PLY's coordinates ('m' for most trained scenes)")
    cage: str = param(description="cage config .json/.yaml (`tactoflow cage`): pose, footprint, margin, depth, resolution",
                       reads="file")
    update_covariance: bool = param(
        False, "also rotate and stretch each Gaussian by the local deformation gradient (the paper keeps covariances fixed)")
    batch_frames: int = param(
        1, "propagate this many messages at once (higher throughput, adds latency of batch_frames - 1 frames)",
        minimum=1, maximum=256)
    node_tolerance_mm: float = param(
        1e-3, "largest allowed difference between the message's rest nodes and the cage config's", minimum=0.0)
    frame_id: str = param("object", "frame_id stamped on the output")


class _PropagatorStage(Stage):
    """Shared machinery: bind in start(), check each message, propagate into fresh arrays, emit."""

    kind = Kind.PROPAGATOR
    inputs = _INPUTS
    outputs = _OUTPUTS

    def _make_propagator(self) -> Any:
        raise NotImplementedError

    def start(self, ctx) -> None:
        from tactoflow.geometry.cage import load_cage
        from tactoflow.geometry.ply import read_ply

        p = self.params
        self._cage = load_cage(p.cage)
        self._g = read_ply(p.object, units=p.object_units)
        self._base = np.ascontiguousarray(self._g.means, dtype=np.float32)  # [N, 3] world mm
        self._prop = self._make_propagator().bind(self._g.means, self._cage, gradients=p.update_covariance)
        self._local_nodes = self._cage.nodes_local.astype(np.float32)  # [C, 3]
        self._pending: list[CageDisplacement] = []
        inside = int(self._cage.contains(self._g.means).sum())
        ctx.log(f"{self.name}: bound {self._g.n:,} Gaussians of {p.object} to a {self._cage.shape} cage "
                f"({inside:,} inside it)")

    def _propagate_kwargs(self, batch: list) -> dict:
        """Extra keyword arguments of the propagator's ``propagate`` for a batch of (message, displacement)."""
        return {}

    def _check(self, msg: CageDisplacement) -> np.ndarray | None:
        dims = tuple(int(v) for v in msg.dims)
        if dims != tuple(self._cage.shape):
            raise TactoflowError(
                f"{self.name}: message cage dims {dims} do not match the cage config {self.params.cage} "
                f"dims {tuple(self._cage.shape)}; use the same cage config in the deformer and here")
        d = np.asarray(msg.displacement, dtype=np.float32)
        nodes = np.asarray(msg.nodes, dtype=np.float32)
        c = self._cage.n_nodes
        if d.shape != (c, 3) or nodes.shape != (c, 3):
            raise TactoflowError(f"{self.name}: message nodes {nodes.shape} / displacement {d.shape}, expected ({c}, 3)")
        dev = float(np.abs(nodes - self._local_nodes).max())
        if dev > self.params.node_tolerance_mm:
            raise TactoflowError(
                f"{self.name}: message rest nodes differ from the cage config {self.params.cage} by up to {dev:.4g} mm "
                "(different footprint, depth or margin?); use the same cage config in the deformer and here")
        if not np.all(np.isfinite(d)):
            return None
        return d

    def process(self, port: str, msg: CageDisplacement, ctx) -> None:
        d = self._check(msg)
        if d is None:
            ctx.count("dropped_nonfinite")
            return
        self._pending.append((msg, d))
        if len(self._pending) >= self.params.batch_frames:
            self._flush(ctx)

    def _flush(self, ctx) -> None:
        if not self._pending:
            return
        batch, self._pending = self._pending, []
        local = np.stack([d for _, d in batch])  # [T, C, 3] local frame
        world = np.ascontiguousarray(local @ self._cage.rotation.T.astype(np.float32))  # [T, C, 3]
        extra = self._propagate_kwargs(batch)  # e.g. continuation's strain [T, 2]
        means = self._prop.propagate(world, base=self._base, **extra)  # [T, N, 3] world mm
        for t, (msg, _) in enumerate(batch):
            g = replace(self._g, means=means[t])
            if self.params.update_covariance:
                from tactoflow.geometry.propagators import update_covariances

                f = self._prop.deformation_gradient(world[t], **{k: v[t] for k, v in extra.items()})
                q, s, bad = update_covariances(f, self._g.quats, self._g.scales)
                g = replace(g, quats=q, scales=s)
                if bad:
                    ctx.count("covariance_degenerate", bad)
            if msg.stale:
                ctx.count("stale_in")
            ctx.emit("gaussians", GaussianState(time_ns=msg.time_ns, means=g.means, frame_id=self.params.frame_id,
                                                gaussians=g))

    def stop(self, ctx) -> None:
        if getattr(self, "_pending", None):
            self._flush(ctx)


class IDWStage(_PropagatorStage):
    name = "idw"
    summary = "the paper's IDW propagation (eq. 1-2): each Gaussian follows its k nearest cage nodes"

    @dataclass(frozen=True, kw_only=True)
    class Params(_CommonParams):
        k: int = param(8, "nearest cage nodes per Gaussian (paper: k-NN IDW)", minimum=1)
        eps: float = param(1e-6, "IDW epsilon added to each distance (mm)", minimum=1e-12)

    def _make_propagator(self) -> Any:
        from tactoflow.geometry.propagators import IDWPropagator

        return IDWPropagator(k=self.params.k, eps=self.params.eps)


class TrilinearStage(_PropagatorStage):
    name = "trilinear"
    summary = "trilinear interpolation in the cage grid: exact inside the cage, clamped to the box outside"

    @dataclass(frozen=True, kw_only=True)
    class Params(_CommonParams):
        pass

    def _make_propagator(self) -> Any:
        from tactoflow.geometry.propagators import TrilinearPropagator

        return TrilinearPropagator()


class BoundaryRigidStage(_PropagatorStage):
    name = "boundary_rigid"
    summary = ("trilinear inside the cage; outside, the rigid or affine motion fitted at the nearest cage boundary "
               "(bent or twisted ends rotate instead of translating)")

    @dataclass(frozen=True, kw_only=True)
    class Params(_CommonParams):
        mode: Literal["rigid", "affine"] = param("rigid", "fit a rotation (rigid) or a full deformation gradient (affine)")
        radius: int = param(1, "neighbourhood of each boundary node for the fit, in nodes ((2r+1)^3 stencil)",
                            minimum=1, maximum=4)

    def _make_propagator(self) -> Any:
        from tactoflow.geometry.propagators import BoundaryRigidPropagator

        return BoundaryRigidPropagator(mode=self.params.mode, radius=self.params.radius)


class ContinuationStage(_PropagatorStage):
    name = "continuation"
    summary = ("IDW inside the cage; along the body, the cage's curvature and twist continued at constant strain "
               "(soft actuators bend and twist like constant-curvature rods)")

    @dataclass(frozen=True, kw_only=True)
    class Params(IDWStage.Params):  # k, eps: the IDW inside the cage
        axis: Literal["auto", "x", "y"] = param(
            "auto", "cage-local axis along the body; auto: the object's in-plane principal axis, at any angle "
                    "(a patch mounted askew), snapped to x or y within 5 deg")
        span: int = param(7, "node spacings at each end of the cage over which the end strain is measured",
                          minimum=1, maximum=64)
        slabs: Literal["inner", "trilinear"] = param(
            "inner", "how the cross-sections whose strain is continued move with the cage: inner (the IDW "
                     "inside, which cage labels and trained deformers are fitted through) or trilinear "
                     "(the reading before 2026-12-24)")
        strain: Literal["cage", "message"] = param(
            "cage", "the bending and twist rates carried past the cage: cage (read from the cage's end slabs) or "
                    "message (the ones each message carries: a deformer with strain_readout)")
        carry: Literal["ends", "body"] = param(
            "ends", "with strain: message, where the message's rates take over from the cage: ends (past its end "
                    "slabs) or body (every slab's frame, from the middle slab outward; the Gaussians inside the cage "
                    "follow their slabs)")
        shear: Literal["cage", "none"] = param(
            "cage", "with strain: message, the lateral and normal shear where the message's rates take over: cage "
                    "(the cage's own) or none (no shear: the body turns about the line of its slabs' frame origins)")

        def __post_init__(self) -> None:
            if self.carry == "body" and self.strain != "message":
                raise ValueError("continuation: carry: body carries the message's rates; set strain: message "
                                 "(a deformer with strain_readout) or drop carry")
            if self.shear == "none" and self.strain != "message":
                raise ValueError("continuation: shear: none drops the cage's shear where the message's rates take "
                                 "over; set strain: message (a deformer with strain_readout) or drop shear")

    def _propagate_kwargs(self, batch: list) -> dict:
        if self.params.strain == "cage":
            return {}
        if any(m.strain is None for m, _ in batch):
            raise TactoflowError(f"{self.name}: strain: message, but a cage message carries no strain; give the "
                                 "deformer a strain_readout (tactoflow fit-strain) or set strain: cage")
        return {"strain": np.array([m.strain for m, _ in batch], np.float64)}

    def _make_propagator(self) -> Any:
        from tactoflow.geometry.continuation import ContinuationPropagator

        return ContinuationPropagator(axis=self.params.axis, span=self.params.span, k=self.params.k, eps=self.params.eps,
                                      slabs=self.params.slabs, carry=self.params.carry, shear=self.params.shear)


STAGES = (IDWStage, TrilinearStage, BoundaryRigidStage, ContinuationStage)
