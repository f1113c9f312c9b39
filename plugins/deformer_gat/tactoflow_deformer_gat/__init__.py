"""tactoflow plugin: the deformer_gat stage (see README.md)."""
