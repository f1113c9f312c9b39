"""Geometry: canonical Gaussians, 3DGS PLY I/O, cages, binding and propagation."""
