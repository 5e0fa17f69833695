"""The project's own error types: the CLI turns these (and only these) into one message and exit 2
(:class:`Interrupted`: one line and exit 130).

Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class MpcCloneError(Exception):
    """Base of every error that names a problem with the user's input or files."""


class InputError(MpcCloneError, ValueError):
    """A bad argument (a count below 1, an unknown mode, a malformed value)."""


class Interrupted(KeyboardInterrupt):
    """The command was interrupted: Ctrl-C, or a solver that caught the SIGINT itself (OSQP does,
    and returns). A KeyboardInterrupt, so nothing mistakes it for a failed step; the message says
    what was kept (the CLI prints ``interrupted: <message>`` and exits 130)."""

