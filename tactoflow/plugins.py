"""Builds the plugin manager: specs -> entry points -> built-ins -> check_pending.

Environment switches (like pytest's):

- ``TACTOFLOW_DISABLE_PLUGIN_AUTOLOAD=1``: load no entry-point plugins, only built-ins
  and the names listed in ``TACTOFLOW_PLUGINS`` (comma-separated entry-point names).
- ``TACTOFLOW_BLOCK_PLUGINS=a,b``: never load these plugins (entry-point names, or
  ``builtin`` for the built-in stages).
- ``TACTOFLOW_TRACE_HOOKS=1``: print every hook call to stderr.
"""

from __future__ import annotations

import difflib
import os
import sys
from dataclasses import dataclass
from functools import lru_cache
from importlib import metadata

import pluggy

from tactoflow import PROJECT_NAME, hookspecs
from tactoflow.errors import TactoflowError
from tactoflow.messages import MessageRegistry
from tactoflow.stage import Kind, Stage

ENTRY_POINT_GROUP = "tactoflow"


def _env_list(name: str) -> list[str]:
    return [s.strip() for s in os.environ.get(name, "").split(",") if s.strip()]


class StageRegistry:
    """Stage classes by name; each knows which plugin registered it."""

    def __init__(self) -> None:
        self._stages: dict[str, type[Stage]] = {}
        self._owner: dict[str, str] = {}
        self._current_plugin = "?"

    def add(self, cls: type[Stage]) -> None:
        """Register a Stage subclass under ``cls.name``."""
        if not (isinstance(cls, type) and issubclass(cls, Stage)):
            raise TactoflowError(f"plugin '{self._current_plugin}' registered {cls!r}, which is not a tactoflow.stage.Stage subclass")
        for attr in ("name", "kind"):
            if not hasattr(cls, attr):
                raise TactoflowError(f"stage class {cls.__qualname__} from '{self._current_plugin}' lacks the class attribute '{attr}'")
        try:
            Kind(cls.kind)
        except ValueError:
            raise TactoflowError(
                f"stage '{cls.name}' from '{self._current_plugin}' has kind {cls.kind!r}; use one of {[k.value for k in Kind]}") from None
        name = cls.name
        if name in self._stages and self._stages[name] is not cls:
            raise TactoflowError(
                f"stage '{name}' is registered by both plugin '{self._owner[name]}' and plugin '{self._current_plugin}'; "
                f"block one with TACTOFLOW_BLOCK_PLUGINS={self._current_plugin}")
        self._stages[name] = cls
        self._owner[name] = self._current_plugin

    def get(self, name: str) -> type[Stage]:
        try:
            return self._stages[name]
        except KeyError:
            close = difflib.get_close_matches(name, list(self._stages), n=3, cutoff=0.5)
            hint = f"did you mean {', '.join(repr(c) for c in close)}?" if close else "run `tactoflow plugins` for the list"
            raise TactoflowError(f"unknown plugin '{name}'; {hint}") from None

    def owner(self, name: str) -> str:
        return self._owner[name]

    def names(self) -> list[str]:
        return sorted(self._stages)

    def __iter__(self):
        return iter(self._stages[n] for n in self.names())


@dataclass
class Plugins:
    """The loaded plugin manager and what its plugins registered."""

    manager: pluggy.PluginManager
    stages: StageRegistry
    messages: MessageRegistry


def _load_entry_points(pm: pluggy.PluginManager, blocked: set[str]) -> None:
    only = set(_env_list("TACTOFLOW_PLUGINS"))
    autoload = os.environ.get("TACTOFLOW_DISABLE_PLUGIN_AUTOLOAD", "") in ("", "0", "false")
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in blocked or (not autoload and ep.name not in only):
            continue
        if pm.has_plugin(ep.name):
            continue
        try:
            plugin = ep.load()
        except Exception as e:  # a broken third-party plugin must say who it is
            raise TactoflowError(f"plugin '{ep.name}' ({ep.value}) failed to import: {e}; fix or uninstall it, "
                                 f"or set TACTOFLOW_BLOCK_PLUGINS={ep.name}") from e
        pm.register(plugin, name=ep.name)


def build_plugins(extra: list | None = None) -> Plugins:
    """A fresh plugin manager with everything registered (not cached).

    ``extra`` are additional plugin objects (modules) registered after the entry points,
    as a test or an embedding application would.
    """
    pm = pluggy.PluginManager(PROJECT_NAME)
    pm.add_hookspecs(hookspecs)
    blocked = set(_env_list("TACTOFLOW_BLOCK_PLUGINS"))
    for name in blocked:
        pm.set_blocked(name)
    _load_entry_points(pm, blocked)
    for plugin in extra or []:
        pm.register(plugin, name=getattr(plugin, "__name__", None))
    if "builtin" not in blocked:
        from tactoflow import stages as builtin

        pm.register(builtin, name="builtin")
    pm.check_pending()
    if os.environ.get("TACTOFLOW_TRACE_HOOKS", "") not in ("", "0"):
        pm.trace.root.setwriter(lambda s: sys.stderr.write(s))
        pm.enable_tracing()

    stages, messages = StageRegistry(), MessageRegistry()
    for impl in pm.hook.tactoflow_register_messages.get_hookimpls():
        messages._current_plugin = pm.get_name(impl.plugin) or "?"
        impl.function(registry=messages)
    for impl in pm.hook.tactoflow_register_stages.get_hookimpls():
        stages._current_plugin = pm.get_name(impl.plugin) or "?"
        impl.function(registry=stages)
    return Plugins(manager=pm, stages=stages, messages=messages)


@lru_cache(maxsize=1)
def get_plugins() -> Plugins:
    """The process-wide plugin set (built once)."""
    return build_plugins()
