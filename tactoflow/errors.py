"""The one user-facing error type.

A :class:`TactoflowError` is a mistake the user can fix (bad YAML, a missing file, a
checkpoint for another cage size). Its message is one line that names the object and
the fix; the CLI prints it without a traceback and exits non-zero. Anything else that
escapes is a bug and keeps its traceback.
"""

from __future__ import annotations


class TactoflowError(Exception):
    """A user error: one line naming the offending object and how to fix it."""
