"""The ``deformer_direct`` stage: the paper's "w/o Cage" ablation, loaded from a checkpoint.

Predicts every Gaussian's displacement from the tactile frame directly
(``tactoflow.learn.models.DirectRegressor``) and emits the deformed Gaussians, so a
pipeline using it has no propagator stage.
"""

from __future__ import annotations

import tactoflow
from tactoflow.learn.stage import DirectDeformerStage


class DeformerDirect(DirectDeformerStage):
    name = "deformer_direct"
    model_kind = "direct"
    summary = "direct regression (paper's w/o Cage ablation): tactile frame -> deformed Gaussians, no cage or propagator"


@tactoflow.hookimpl
def tactoflow_register_stages(registry) -> None:
    registry.add(DeformerDirect)
