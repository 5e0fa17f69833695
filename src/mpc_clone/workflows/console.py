"""The terminal every command prints to (its own module: the CLI, the study's Tune callback and
the commands all make one, and none of them imports another for it)."""

from __future__ import annotations

from rich.console import Console


def make_console() -> Console:
    """Rich console; logs and pipes get 160 columns instead of rich's 80 so tables stay readable."""
    console = Console()
    return console if console.is_terminal else Console(width=160)
