"""The project's own error types: the CLI turns these (and only these) into one message and exit 2.

Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class MpcCloneError(Exception):
    """Base of every error that names a problem with the user's input or files."""


class InputError(MpcCloneError, ValueError):
    """A bad argument (a count below 1, an unknown mode, a malformed value)."""
