"""Every tactoflow plugin hook, in one module.

A plugin is any module or object with functions marked ``@tactoflow.hookimpl`` whose
names match a spec below. Built-in stages register through exactly these hooks.
"""

from __future__ import annotations

import pluggy

from tactoflow import PROJECT_NAME

hookspec = pluggy.HookspecMarker(PROJECT_NAME)


@hookspec
def tactoflow_register_stages(registry) -> None:
    """Add stage classes to the registry: ``registry.add(MyStage)``.

    Called once per plugin manager. ``registry`` is a :class:`tactoflow.plugins.StageRegistry`;
    a stage name registered twice is an error that names both plugins.
    """


@hookspec
def tactoflow_register_messages(registry) -> None:
    """Add message types to the registry: ``registry.add(MyMessage)``.

    A message type is a :class:`tactoflow.messages.Message` subclass with a unique
    ``type_name`` and an ``encode``/``decode`` pair; the same bytes travel over Zenoh and
    land in MCAP.
    """


@hookspec
def tactoflow_add_commands(subparsers) -> None:
    """Add CLI verbs: ``p = subparsers.add_parser("name", help=...)``, then
    ``p.set_defaults(func=run)`` where ``run(args) -> int``. Import heavy modules inside
    ``run`` so `tactoflow --help` stays fast.
    """
