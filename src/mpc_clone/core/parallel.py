"""Worker processes shared by data generation, labelling and evaluation.

Workers block SIGINT: Ctrl-C is the parent's to handle (it terminates the pool).

``forkserver`` where available, else ``spawn``: never a plain ``fork`` of a process that may hold
torch, MLflow or Lightning threads (a forked child can deadlock on their locks). Whatever a worker
needs (its initializer and its arguments) must therefore pickle: module-level functions, or
``functools.partial`` of them. CasADi functions and OSQP solvers do not pickle, so every worker
builds its own expert.
"""

from __future__ import annotations

import multiprocessing as mp
import pickle
from collections.abc import Callable
from multiprocessing.pool import Pool
from typing import Any

from mpc_clone.core.errors import InputError
from mpc_clone.core.interrupts import block_for_this_process


def worker_context() -> mp.context.BaseContext:
    methods = mp.get_all_start_methods()
    return mp.get_context("forkserver" if "forkserver" in methods else "spawn")


def one_thread() -> None:
    """Run this process on one thread (per-worker figures; no oversubscription of the machine)."""
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency, but the core does not need it
        return
    torch.set_num_threads(1)


def _init(initializer: Callable[..., None] | None, args: tuple) -> None:
    # Ctrl-C reaches the whole foreground process group: the parent alone handles it (and ends
    # the pool); a worker never sees it, so it prints no traceback and no native solver in it
    # (OSQP installs its own handler while it solves) catches it
    block_for_this_process()
    one_thread()
    if initializer is not None:
        initializer(*args)


def make_pool(workers: int, initializer: Callable[..., None] | None = None, initargs: tuple = ()) -> Pool:
    """A pool of ``workers`` one-thread processes; ``initializer(*initargs)`` runs once in each.

    Raises:
        InputError: ``workers < 1``, or an initializer/argument that does not pickle (named).
    """
    if workers < 1:
        raise InputError(f"workers must be >= 1, got {workers}")
    for item in (initializer, *initargs):
        check_picklable(item, f"workers={workers}")
    return worker_context().Pool(workers, _init, (initializer, initargs))


def check_picklable(obj: Any, why: str) -> None:
    try:
        pickle.dumps(obj)
    except Exception as exc:
        raise InputError(
            f"{why} needs picklable worker arguments (a module-level function or a functools.partial of one),"
            f" got {obj!r}: {exc}"
        ) from exc
