"""Training-time augmentation of the rig's frames (docs/training.md, "Narrow bodies").

A patch wrapped round a body narrower than itself has its outer rows on the body's side
faces. There a bend along the body barely curves the surface, so those taxels read weaker
than the ones on the face the body bends. This sensor tells a bend's axis by the same
kind of cue: a bend reads weaker at the patch's edges along the bend than across it
(docs/sensor_model.md, shear lag). So a fabric-trained network can read a narrow body's
bend as a bend about the other axis, as it does on ``pneunet_bending.stl`` (20 mm wide). The
rig's sheet is wider than the patch and never shows it.

:func:`narrow_body_factors` is a per-taxel gain for a calibrated frame. Taxels farther
than half the body width from the bend's span axis (the line through the patch centre
along the bend direction) are scaled by ``side``, with a logistic step ``edge_mm`` wide.
The labels stay the bend's own: the body bends the same whether or not the sides feel it.
"""

from __future__ import annotations

import math

import torch

__all__ = ["narrow_body_factors"]


def narrow_body_factors(taxel_uv: torch.Tensor, span_deg: torch.Tensor, width_mm: torch.Tensor,
                        side: torch.Tensor, edge_mm: float = 1.0) -> torch.Tensor:
    """Per-taxel gains [B, H, W] for frames of bends along ``span_deg`` [B] (degrees from the
    patch's u axis), read on bodies ``width_mm`` [B] wide whose side faces read ``side`` [B]
    (0: nothing, 1: as the bent face). ``taxel_uv`` [H, W, 2]: the taxel centres in the patch
    plane (mm, patch centre at 0)."""
    th = span_deg * (math.pi / 180.0)
    u, v = taxel_uv[..., 0], taxel_uv[..., 1]  # [H, W]
    d = (-torch.sin(th)[:, None, None] * u + torch.cos(th)[:, None, None] * v).abs()  # [B, H, W]
    step = torch.sigmoid((d - 0.5 * width_mm[:, None, None]) / edge_mm)
    return 1.0 - (1.0 - side[:, None, None]) * step
