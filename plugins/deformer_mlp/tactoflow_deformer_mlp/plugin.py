"""The ``deformer_mlp`` stage: the paper's "Cage + MLP" ablation, loaded from a checkpoint.

The same encoder as the GAT deformer; an MLP maps [node position, frame feature] to each
node's offset independently, with no message passing (``tactoflow.learn.models.MLPCageDeformer``).
Swap ``plugin: deformer_gat`` for ``plugin: deformer_mlp`` (and the checkpoint) in a pipeline.
"""

from __future__ import annotations

import tactoflow
from tactoflow.learn.stage import CageDeformerStage


class DeformerMLP(CageDeformerStage):
    name = "deformer_mlp"
    model_kind = "mlp"
    summary = "MLP cage deformer (paper's Cage + MLP ablation): tactile frame -> cage node displacements, from a checkpoint"


@tactoflow.hookimpl
def tactoflow_register_stages(registry) -> None:
    registry.add(DeformerMLP)
