"""``ema``: exponential moving average of cage displacements (paper, "Training Objective":
EMA smoothing is optionally applied at inference to improve temporal stability).

s <- alpha * x + (1 - alpha) * s per node; ``alpha`` is live-settable (`tactoflow param set`),
1 passes frames through. A message with non-finite displacements is rejected and counted
(``rejected_nonfinite``) and the state stays as it was; a message for another cage
(other dims or rest nodes) restarts the average.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from tactoflow.messages import CageDisplacement
from tactoflow.stage import Kind, Port, Stage, param


class EMAStage(Stage):
    name = "ema"
    kind = Kind.FILTER
    summary = "exponential moving average of cage displacements (live-settable alpha; 1 = off)"
    inputs = (Port("in", CageDisplacement.type_name, "cage node displacements [C, 3] mm"),)
    outputs = (Port("out", CageDisplacement.type_name, "smoothed cage node displacements [C, 3] mm"),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        alpha: float = param(0.5, "weight of the newest frame in (0, 1]; smaller smooths more, 1 passes through",
                             live=True, minimum=1e-6, maximum=1.0)

    def start(self, ctx) -> None:
        from tactoflow.learn.infer import EMA

        self._ema = EMA(self.params.alpha)
        self._strain = EMA(self.params.alpha)  # the (bend, twist) rates a deformer's strain_readout adds
        self._key: tuple | None = None

    def on_param_change(self, name: str) -> None:
        if name == "alpha":
            self._ema.alpha = self._strain.alpha = self.params.alpha

    def process(self, port: str, msg: CageDisplacement, ctx) -> None:
        d = np.asarray(msg.displacement, dtype=np.float32)  # [C, 3]
        if not np.all(np.isfinite(d)):
            self._ema.rejected += 1
            ctx.count("rejected_nonfinite")
            return
        key = (tuple(msg.dims), msg.cage_id)
        if key != self._key:  # another cage: start the average afresh
            self._ema.reset()
            self._strain.reset()
            self._key = key
        s = self._ema.update(d)
        strain = msg.strain
        if strain is not None:  # the deformer's beyond-cage rates, smoothed alike
            strain = tuple(float(v) for v in self._strain.update(np.asarray(strain, np.float32)))
        ctx.emit("out", replace(msg, displacement=s, strain=strain))


STAGES = (EMAStage,)
