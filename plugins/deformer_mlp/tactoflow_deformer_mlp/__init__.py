"""tactoflow plugin: the deformer_mlp stage (see README.md)."""
