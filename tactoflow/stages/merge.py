"""The ``merge_gaussians`` stage: several cages, one object.

Each patch region has its own cage on the object (``tactoflow cage``), its own deformer
and its own propagator, which moves every Gaussian of the object as that one cage
says. This stage combines them into one deformed object: a Gaussian's displacement is
the weighted sum of the regions' displacements, a region's weight on a Gaussian being
its *binding*: 1 inside the region's cage box, falling linearly to 0 at ``falloff_mm``
outside it (overlapping boxes share, normalised so weights sum to at most 1). A
Gaussian no cage reaches stays at rest (``outside: rest``), or every Gaussian follows the cages fully,
one no cage reaches its nearest (``outside: nearest``, e.g. behind ``boundary_rigid``
propagators whose ends rotate).

A region whose propagator has not sent anything yet counts as undeformed; one that
stops sending (its patch died or froze: nothing flows down its chain) keeps its last
displacement. Give the inputs ``stale_after`` and such a region is also *marked*: listed
in the output's ``frame_id`` as ``<frame_id>?stale=<region indexes>`` and counted per
region (``stale_<port>``), while the other regions go on updating.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.messages import GaussianState
from tactoflow.stage import Kind, Port, Stage, param


def region_weights(means: np.ndarray, cages: list[Any], falloff_mm: float,
                   outside: Literal["rest", "nearest"] = "rest") -> np.ndarray:
    """[R, N] float32 binding weights of R cages on N Gaussians (centres ``means`` [N, 3] world mm).

    ``w[r, n] = clip(1 - d(n, box r) / falloff_mm, 0, 1)`` with ``d`` the distance (mm) from
    the Gaussian to cage r's box (0 inside; ``falloff_mm = 0``: inside only); columns
    summing to more than 1 are normalised to 1 (``outside: rest``: a Gaussian in the
    falloff zone of one cage fades towards rest). With ``outside: nearest`` every column
    sums to 1: a Gaussian no cage reaches gets weight 1 on the cage whose box is nearest.
    """
    means = np.asarray(means, np.float64)  # [N, 3]
    dist = np.empty((len(cages), len(means)))  # [R, N] mm
    for r, cage in enumerate(cages):
        loc = cage.to_local(means)  # [N, 3] cage-local mm
        below, above = np.maximum(cage.lo - loc, 0.0), np.maximum(loc - cage.hi, 0.0)
        dist[r] = np.linalg.norm(below + above, axis=1)
    if falloff_mm > 0:
        w = np.clip(1.0 - dist / falloff_mm, 0.0, 1.0)
    else:
        w = (dist <= 1e-9).astype(np.float64)
    total = w.sum(axis=0)  # [N]
    w /= np.maximum(total, 1.0)
    if outside == "nearest":
        lonely = total <= 0
        w[:, ~lonely] /= np.minimum(total[~lonely], 1.0)  # never fade towards rest: weights sum to 1
        w[:, lonely] = 0.0
        w[np.argmin(dist[:, lonely], axis=0), np.flatnonzero(lonely)] = 1.0
    return w.astype(np.float32)


class MergeGaussians(Stage):
    name = "merge_gaussians"
    kind = Kind.FILTER
    summary = ("several cages, one object: combine per-region propagated Gaussians by each cage's binding weight; "
               "a silent region holds its last displacement and is marked stale")
    dynamic_inputs = True
    _REFRESH = 1024  # full recomputation of the weighted sum every this many messages
    outputs = (Port("gaussians", GaussianState.type_name,
                    "the merged Gaussians [N, 3] world mm (full splat in-process); frame_id '<frame_id>?stale=<regions>' "
                    "while regions are stale"),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        object: str = param(description="the object's canonical Gaussians (the PLY every region's propagator binds)",
                             reads="file")
        object_units: Literal["mm", "m"] = param("mm", "units of the object PLY's coordinates")
        regions: list[dict] = param(description="one per input port, in region order: {input: PORT, cage: CAGE.json} "
                                                "(the cage that region's deformer and propagator use)")
        falloff_mm: float = param(10.0, "a region's weight falls from 1 at its cage box to 0 this far outside it "
                                        "(0 = only Gaussians inside the box)", minimum=0.0)
        outside: Literal["rest", "nearest"] = param(
            "rest", "Gaussians no cage reaches: stay at rest, or follow the region whose cage is nearest")
        frame_id: str = param("object", "frame_id stamped on the output (before '?stale=')")

    def start(self, ctx) -> None:
        from tactoflow.geometry.cage import load_cage
        from tactoflow.geometry.ply import read_ply

        p = self.params
        ports = list(ctx.input_topics())
        if not p.regions:
            raise TactoflowError(f"{ctx.stage_id}: regions is empty; give one {{input: PORT, cage: CAGE.json}} per input")
        self._index: dict[str, int] = {}
        for i, reg in enumerate(p.regions):
            if not isinstance(reg, dict) or set(reg) != {"input", "cage"}:
                raise TactoflowError(f"{ctx.stage_id}: regions[{i}] is {reg!r}; expected {{input: PORT, cage: CAGE.json}}")
            if reg["input"] not in ports:
                raise TactoflowError(f"{ctx.stage_id}: regions[{i}] names input '{reg['input']}', which is not wired; "
                                     f"inputs: {', '.join(ports)}")
            if reg["input"] in self._index:
                raise TactoflowError(f"{ctx.stage_id}: input '{reg['input']}' is in regions twice; one region per input")
            self._index[reg["input"]] = i
        unbound = [q for q in ports if q not in self._index]
        if unbound:
            raise TactoflowError(f"{ctx.stage_id}: input '{unbound[0]}' has no entry in regions; add "
                                 f"{{input: {unbound[0]}, cage: CAGE.json}}")
        cages = [load_cage(reg["cage"]) for reg in p.regions]
        self._g = read_ply(p.object, units=p.object_units)
        self._base = np.ascontiguousarray(self._g.means, dtype=np.float32)  # [N, 3] world mm
        self._w = region_weights(self._base, cages, p.falloff_mm, p.outside)  # [R, N]
        self._disp = np.zeros((len(cages), len(self._base), 3), np.float32)  # [R, N, 3] last displacement per region
        # sum_r w_r disp_r, updated by the one region that changed (float64; recomputed in full
        # every _REFRESH updates so rounding cannot accumulate)
        self._acc = np.zeros((len(self._base), 3), np.float64)
        self._updates = 0
        self._ports = [reg["input"] for reg in p.regions]
        bound = (self._w > 0).sum(axis=1)
        ctx.log(f"{self.name}: {len(self._base):,} Gaussians of {p.object}, {len(cages)} regions binding "
                + ", ".join(f"{q} {n:,}" for q, n in zip(self._ports, bound)))

    def process(self, port: str, msg: GaussianState, ctx) -> None:
        r = self._index[port]
        means = np.asarray(msg.means, np.float32)  # [N, 3]
        if means.shape != self._base.shape:
            raise TactoflowError(f"{self.name}: input '{port}' has {means.shape[0]} Gaussians, the object "
                                 f"{self.params.object} {len(self._base)}; propagate the same object PLY in every region")
        disp = means - self._base
        self._updates += 1
        if self._updates % self._REFRESH == 0:
            self._disp[r] = disp
            self._acc = np.einsum("rn,rnc->nc", self._w.astype(np.float64), self._disp)
        else:
            self._acc += self._w[r][:, None] * (disp - self._disp[r])
            self._disp[r] = disp
        merged = (self._base + self._acc).astype(np.float32)  # [N, 3] world mm
        stale = sorted(self._index[q] for q in ctx.stale_inputs() if q in self._index)
        frame_id = self.params.frame_id
        if stale:
            frame_id += "?stale=" + ",".join(str(i) for i in stale)
            for i in stale:
                ctx.count(f"stale_{self._ports[i]}")
        ctx.emit("gaussians", GaussianState(time_ns=msg.time_ns, means=merged, frame_id=frame_id,
                                            gaussians=replace(self._g, means=merged)))


STAGES = (MergeGaussians,)
