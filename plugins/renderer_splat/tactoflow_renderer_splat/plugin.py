"""Registers the renderer stages (filled in by the rendering stage module)."""

from __future__ import annotations

import tactoflow


@tactoflow.hookimpl
def tactoflow_register_stages(registry) -> None:
    try:
        from tactoflow_renderer_splat.stage import STAGES
    except ImportError:  # the stage module lands with the renderer-stage work
        return
    for cls in STAGES:
        registry.add(cls)
