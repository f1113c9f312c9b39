"""Seeded synthetic scenes for tests, benchmarks and demos (no file needed)."""

from __future__ import annotations

import numpy as np

from tactoflow.geometry.gaussians import Gaussians

from .sh import C0


def random_gaussians(
    n: int, *, seed: int = 0, sh_degree: int = 0, spread: float = 20.0, scale_range: tuple[float, float] = (0.3, 4.0)
) -> Gaussians:
    """n Gaussians with normal centres (std `spread` mm), random rotations and anisotropic
    scales, uniform opacities in [0, 1] and random SH coefficients of `sh_degree`."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Gaussians(
        means=rng.normal(scale=spread, size=(n, 3)).astype(np.float32),
        scales=rng.uniform(*scale_range, size=(n, 3)).astype(np.float32),
        quats=q.astype(np.float32),
        opacities=rng.uniform(0.0, 1.0, size=n).astype(np.float32),
        sh=rng.normal(scale=0.4, size=(n, (sh_degree + 1) ** 2, 3)).astype(np.float32),
    )


def torus_gaussians(
    n: int, *, seed: int = 0, major: float = 40.0, minor: float = 15.0, overlap: float = 1.5, sh_degree: int = 0
) -> Gaussians:
    """An object-like scene: n flat splats tiling a torus (radii in mm) about the z axis,
    each `overlap` x the mean spacing wide, as a trained surface splat would be."""
    rng = np.random.default_rng(seed)
    # Area-uniform samples: accept the tube angle with probability ~ (R + r cos v).
    u = rng.uniform(0, 2 * np.pi, 3 * n)
    v = rng.uniform(0, 2 * np.pi, 3 * n)
    keep = rng.uniform(0, major + minor, 3 * n) < major + minor * np.cos(v)
    u, v = u[keep][:n], v[keep][:n]
    ring = major + minor * np.cos(v)
    means = np.stack([ring * np.cos(u), ring * np.sin(u), minor * np.sin(v)], axis=1)
    normal = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], axis=1)
    # Quaternion taking +z to the normal: axis z x n, angle acos(n_z).
    half = np.arccos(np.clip(normal[:, 2], -1, 1)) / 2
    axis = np.stack([-normal[:, 1], normal[:, 0], np.zeros(len(u))], axis=1)
    axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
    quats = np.concatenate([np.cos(half)[:, None], np.sin(half)[:, None] * axis], axis=1)
    spacing = np.sqrt(4 * np.pi**2 * major * minor / n)
    s = spacing * overlap * rng.uniform(0.7, 1.3, size=(len(u), 2))
    scales = np.concatenate([s, 0.1 * s[:, :1]], axis=1)
    base = 0.5 + 0.4 * np.stack([np.cos(3 * u), np.sin(2 * v), np.cos(u + v)], axis=1)
    sh = rng.normal(scale=0.05, size=(len(u), (sh_degree + 1) ** 2, 3))
    sh[:, 0] = (base - 0.5) / C0
    return Gaussians(
        means=means.astype(np.float32),
        scales=scales.astype(np.float32),
        quats=quats.astype(np.float32),
        opacities=rng.uniform(0.5, 1.0, size=len(u)).astype(np.float32),
        sh=sh.astype(np.float32),
    )


# The speed benchmarks' view of the torus (benchmarks/bench_render.py and `tactoflow bench`):
# it fills about a fifth of the image.
BENCH_VIEW = {"azimuth_deg": 30.0, "elevation_deg": 35.0, "distance": 150.0, "target": (0.0, 0.0, 0.0)}


def benchmark_scene(n: int, width: int, height: int):
    """The speed benchmarks' scene: the seeded torus of n splats seen from BENCH_VIEW.
    Returns (gaussians, camera)."""
    from .camera import Camera

    return torus_gaussians(n, seed=0), Camera.orbit(**BENCH_VIEW, width=width, height=height)
