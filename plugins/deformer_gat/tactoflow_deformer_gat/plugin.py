"""The ``deformer_gat`` stage: the paper's graph-attention cage deformer, loaded from a checkpoint.

A lightweight CNN encodes the tactile frame, two GATConv layers and a GraphConv over the
cage graph predict every node's offset (paper, "Graph Attention Cage Deformer"; model in
``tactoflow.learn.models.GATCageDeformer``). Inference takes the model's fast path
(fixed neighbour table, precomputed first-layer projection) under ``torch.inference_mode``.
"""

from __future__ import annotations

import tactoflow
from tactoflow.learn.stage import CageDeformerStage


class DeformerGAT(CageDeformerStage):
    name = "deformer_gat"
    model_kind = "gat"
    summary = "GAT cage deformer (paper): tactile frame -> cage node displacements [C, 3] mm, from a checkpoint"


@tactoflow.hookimpl
def tactoflow_register_stages(registry) -> None:
    registry.add(DeformerGAT)
