"""tactoflow plugin: the deformer_direct stage (see README.md)."""
