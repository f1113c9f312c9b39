"""Built-in generic stages. They register through the same hook as any third-party plugin.

Each module in this package lists its stage classes in a module-level ``STAGES`` tuple;
modules import their heavy dependencies (torch, rerun, numba) inside ``start()``, so
listing the plugins stays fast.
"""

from __future__ import annotations

import importlib
import pkgutil

from tactoflow import hookimpl
from tactoflow.messages import BUILTIN_MESSAGES


@hookimpl
def tactoflow_register_messages(registry) -> None:
    for cls in BUILTIN_MESSAGES:
        registry.add(cls)


@hookimpl
def tactoflow_register_stages(registry) -> None:
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{__name__}.{info.name}")
        for cls in getattr(module, "STAGES", ()):
            registry.add(cls)
