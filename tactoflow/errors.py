"""The one user-facing error type.

A :class:`TactoflowError` is a mistake the user can fix (bad YAML, a missing file, a
checkpoint for another cage size). Its message is one line that names the object and
the fix; the CLI prints it without a traceback and exits non-zero. So does a file-system
error (an ``OSError`` naming a path: a folder where a file was wanted, a missing folder).
Anything else that escapes is a bug and keeps its traceback.
"""

from __future__ import annotations


class TactoflowError(Exception):
    """A user error: one line naming the offending object and how to fix it."""


def where_relative(path: object) -> str:
    """`` (relative to the current folder, CWD)`` for a relative path, else nothing: the tail of
    a "not found" message, since a pipeline's paths resolve against where `tactoflow` runs."""
    import os
    from pathlib import Path

    return "" if Path(str(path)).is_absolute() else f" (relative to the current folder, {os.getcwd()})"
