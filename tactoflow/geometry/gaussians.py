"""The in-memory Gaussian splat container shared by geometry, simulation and rendering."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from tactoflow.errors import TactoflowError


@dataclass(frozen=True)
class Gaussians:
    """N anisotropic 3D Gaussians, activated values, millimetres.

    Attributes:
        means: [N, 3] float32 centres (mm).
        scales: [N, 3] float32 standard deviations along the local axes (mm, linear, not log).
        quats: [N, 4] float32 unit rotations, (w, x, y, z).
        opacities: [N] float32 in [0, 1] (sigmoid already applied).
        sh: [N, K, 3] float32 spherical-harmonic colour coefficients, K = (degree + 1) ** 2;
            sh[:, 0] is the DC term (RGB = 0.5 + C0 * sh[:, 0] for degree 0).
    """

    means: np.ndarray  # [N, 3]
    scales: np.ndarray  # [N, 3]
    quats: np.ndarray  # [N, 4]
    opacities: np.ndarray  # [N]
    sh: np.ndarray  # [N, K, 3]

    def __post_init__(self) -> None:
        n = self.means.shape[0] if self.means.ndim == 2 else -1
        checks = {
            "means": (self.means, (n, 3)),
            "scales": (self.scales, (n, 3)),
            "quats": (self.quats, (n, 4)),
            "opacities": (self.opacities, (n,)),
        }
        for name, (arr, shape) in checks.items():
            if arr.shape != shape:
                raise TactoflowError(
                    f"Gaussians.{name} has shape {arr.shape}, expected {shape}; "
                    "pass arrays with one row per Gaussian"
                )
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3:
            raise TactoflowError(
                f"Gaussians.sh has shape {self.sh.shape}, expected ({n}, K, 3) with K = (degree+1)^2"
            )
        degree = int(round(np.sqrt(self.sh.shape[1]))) - 1
        if (degree + 1) ** 2 != self.sh.shape[1] or degree > 3:
            raise TactoflowError(
                f"Gaussians.sh has {self.sh.shape[1]} coefficients per channel; expected 1, 4, 9 or 16"
            )

    @property
    def n(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return int(round(np.sqrt(self.sh.shape[1]))) - 1

    def with_means(self, means: np.ndarray) -> "Gaussians":
        """The same Gaussians moved to new centres [N, 3] (what a propagator outputs)."""
        return replace(self, means=np.ascontiguousarray(means, dtype=np.float32))
