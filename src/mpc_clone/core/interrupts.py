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

import ctypes
import ctypes.util
import signal
import threading
from collections.abc import Callable
from typing import NoReturn

from mpc_clone.core.errors import Interrupted

_hit = False
_blocked_here = False  # SIGINT blocked for the whole process (a pool worker): nothing to defer


def block_for_this_process() -> None:
    """A pool worker: SIGINT is the parent's to handle, this process never sees it."""
    global _blocked_here
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    _blocked_here = True


class _Mask:
    """``pthread_sigmask`` through libc: about a third of ``signal.pthread_sigmask``'s cost, which
    builds Python sets each call; it runs around every MPC solve."""

    def __init__(self) -> None:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        self.fn = libc.pthread_sigmask
        self.sigint = ctypes.create_string_buffer(256)  # a sigset_t (128 bytes on Linux, 4 on macOS)
        if libc.sigemptyset(self.sigint) != 0 or libc.sigaddset(self.sigint, int(signal.SIGINT)) != 0:
            raise OSError("sigaddset failed")
        self.block_how, self.set_how = int(signal.SIG_BLOCK), int(signal.SIG_SETMASK)

    def block(self, old: ctypes.Array) -> None:
        if self.fn(self.block_how, self.sigint, old) != 0:
            raise OSError(ctypes.get_errno(), "pthread_sigmask failed")

    def restore(self, old: ctypes.Array) -> None:
        self.fn(self.set_how, old, None)


try:
    _MASK: _Mask | None = _Mask() if hasattr(signal, "pthread_sigmask") else None
except (OSError, AttributeError, TypeError):  # no libc pthread_sigmask here: Python's own
    _MASK = None


class _Deferred(threading.local):
    """The context manager of :func:`deferred`: the outermost level of a thread blocks SIGINT and
    restores the thread's mask at its end; nested levels only count."""

    def __init__(self) -> None:
        self.depth = 0
        self.old = ctypes.create_string_buffer(256)
        self.previous: set | None = None

    def __enter__(self) -> None:
        self.depth += 1
        if self.depth > 1 or _blocked_here:
            return
        if _MASK is not None:
            _MASK.block(self.old)
        elif hasattr(signal, "pthread_sigmask"):
            self.previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})

    def __exit__(self, *exc) -> None:
        self.depth -= 1
        if self.depth > 0 or _blocked_here:
            return
        if _MASK is not None:
            _MASK.restore(self.old)  # a Ctrl-C that came meanwhile is delivered here
        elif self.previous is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, self.previous)


_DEFERRED = _Deferred()


def deferred() -> _Deferred:
    """``with deferred():`` blocks SIGINT in this thread for the block; a Ctrl-C meanwhile arrives
    (as KeyboardInterrupt) when the block ends. A pool worker, whose SIGINT stays blocked, skips it."""
    return _DEFERRED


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
