"""tactoflow: camera-free, zero-shot 3D deformation reconstruction from tactile arrays.

Plugin authors need two names from here: :data:`hookimpl` to mark their hook
implementations, and :class:`tactoflow.stage.Stage` to subclass.
"""

from __future__ import annotations

import pluggy

__version__ = "0.1.0"

PROJECT_NAME = "tactoflow"
hookimpl = pluggy.HookimplMarker(PROJECT_NAME)

__all__ = ["hookimpl", "__version__", "PROJECT_NAME"]
