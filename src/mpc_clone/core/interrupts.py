"""Ctrl-C, one policy for every process and command.

* The terminal sends SIGINT to the whole foreground process group. Pool workers block it
  (:mod:`mpc_clone.core.parallel`): the parent alone ends the command and terminates its pool.
* Native solvers that install their own SIGINT handler while they solve (OSQP does, prints
  "Solver interrupted" and returns, and can swallow a signal that lands after its last check) run
  inside :func:`deferred`: SIGINT is blocked for the solve and delivered to Python right after it,
  as a KeyboardInterrupt. A solve that still reports an interrupt ends the command through
  :func:`solver_interrupted`; an interrupt is never an unsolved step or a label.
* A command's boundary (``mpc-clone``'s ``main``) calls :func:`install`, so an interrupt that a
  library turned into something else (Lightning catches KeyboardInterrupt in ``fit`` and calls
  ``sys.exit(1)``) is still recognised (:func:`was_interrupt`).
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import NoReturn

from mpc_clone.core.errors import Interrupted

_SIGINT = {signal.SIGINT}
_hit = False


@contextmanager
def deferred() -> Iterator[None]:
    """Block SIGINT in this thread for the block; a Ctrl-C meanwhile arrives when it ends."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, _SIGINT)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def solver_interrupted(what: str) -> NoReturn:
    """A native solver caught SIGINT itself and returned: give the signal back to Python, whose
    handler raises KeyboardInterrupt here; where SIGINT is ignored, still end (:class:`Interrupted`)."""
    signal.raise_signal(signal.SIGINT)
    raise Interrupted(what)


def _on_sigint(signum, frame) -> None:
    global _hit
    _hit = True
    raise KeyboardInterrupt


def install() -> Callable[[], None]:
    """Remember SIGINTs from now on (raising KeyboardInterrupt as Python's default handler does);
    returns the function that restores the previous handler."""
    global _hit
    _hit = False
    if threading.current_thread() is not threading.main_thread():
        return lambda: None  # signal handlers belong to the main thread
    previous = signal.signal(signal.SIGINT, _on_sigint)
    return lambda: signal.signal(signal.SIGINT, previous)


def was_interrupt(exc: BaseException | None = None) -> bool:
    """``exc`` is an interrupt, or the ``SystemExit`` a library made of one since :func:`install`."""
    return isinstance(exc, KeyboardInterrupt) or (_hit and (exc is None or isinstance(exc, SystemExit)))
