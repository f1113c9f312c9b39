"""A deformer that predicts no deformation: the zero baseline for every table."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tactoflow.messages import CageDisplacement, TactileFrame  # noqa: F401 - CageDisplacement names the port type
from tactoflow.stage import Kind, Port, Stage, param


class StaticDeformer(Stage):
    name = "static"
    kind = Kind.DEFORMER
    summary = "zero cage displacement for every frame (the 'no deformation' baseline)"
    inputs = (Port("tactile", TactileFrame.type_name, "tactile frames (only their time is used)"),)
    outputs = (Port("cage", CageDisplacement.type_name, "all-zero cage displacements"),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        cage: str = param(description="cage config (JSON/YAML, see docs/geometry.md)", reads="file")

    def start(self, ctx) -> None:
        from tactoflow.geometry.cage import load_cage

        self._cage = load_cage(self.params.cage)
        self._zero = np.zeros((self._cage.n_nodes, 3), np.float32)

    def process(self, port, msg, ctx) -> None:
        from tactoflow.stages.propagators import cage_message

        ctx.emit("cage", cage_message(self._cage, self._zero, msg.time_ns))


STAGES = (StaticDeformer,)
