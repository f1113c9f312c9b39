"""Registers the renderer's stages (render_splat, splat_sequence, web_panel) with tactoflow."""

from __future__ import annotations

import tactoflow
from tactoflow_renderer_splat.stage import STAGES


@tactoflow.hookimpl
def tactoflow_register_stages(registry) -> None:
    for cls in STAGES:
        registry.add(cls)
