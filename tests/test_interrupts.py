"""Ctrl-C's policy (core/interrupts.py): a SIGINT during a solve is raised after it, a solver that
reports an interrupt ends the command, pool workers never see SIGINT."""

from __future__ import annotations

import os
import signal
from types import SimpleNamespace

import numpy as np
import osqp
import pytest

from mpc_clone.core import interrupts
from mpc_clone.core.errors import Interrupted
from mpc_clone.core.mpc import LinearMPC

SOLVE_LOOP = """
import sys, numpy as np
from mpc_clone.core.mpc import LinearMPC
mpc, n = LinearMPC(3), 0
x0, x_ref = np.zeros(6), np.r_[1.0, 0.5, -0.5, 0.0, 0.0, 0.0]
print("ready", flush=True)
try:
    while True:
        mpc.reset()
        mpc.solve(x0, x_ref, np.eye(3), -5 * np.ones(3), 5 * np.ones(3))
        n += 1
except KeyboardInterrupt:
    print("KeyboardInterrupt after", n, "solves", flush=True)
"""


@pytest.mark.parametrize("attempt", range(3))
def test_ctrl_c_during_back_to_back_solves_always_ends_them(attempt):
    """A process that does nothing but solve QPs (generate with one worker): OSQP's own handler
    used to take the SIGINT (printing "Solver interrupted") or lose it, and the loop ran on."""
    import subprocess
    import sys
    import time

    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-c", SOLVE_LOOP], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.5 + 0.3 * attempt)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)  # the old code could loop here forever
    finally:  # a lost signal must not leave the loop spinning after the test
        proc.kill()
        proc.wait()
    assert "KeyboardInterrupt after" in out and "Solver interrupted" not in out + err, out + err


def test_sigint_is_unblocked_after_a_solve():
    LinearMPC(3).solve(np.zeros(6), np.ones(6))
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, set())


def test_an_mpc_solve_interrupted_by_sigint_raises_instead_of_returning_unsolved(monkeypatch):
    mpc = LinearMPC(3)
    x0, x_ref = np.zeros(6), np.r_[1.0, 0.5, -0.5, 0.0, 0.0, 0.0]
    assert mpc.solve(x0, x_ref).solved
    solver = mpc._solver("identity")
    real = solver.solve

    def interrupted(**kwargs):  # what OSQP returns when its own handler caught the SIGINT
        res = real(**kwargs)
        return SimpleNamespace(x=res.x, y=res.y, info=SimpleNamespace(
            status_val=int(osqp.SolverStatus.OSQP_SIGINT), status="interrupted", iter=3))  # fmt: skip

    monkeypatch.setattr(solver, "solve", interrupted)
    with pytest.raises(KeyboardInterrupt):
        mpc.solve(x0, x_ref)


def test_an_interrupt_where_sigint_is_ignored_still_ends_the_command():
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with pytest.raises(Interrupted, match="a solve"):
            interrupts.solver_interrupted("a solve")
    finally:
        signal.signal(signal.SIGINT, previous)


def _mask(_):
    return signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, set())


def test_pool_workers_block_sigint():
    from mpc_clone.core.parallel import make_pool

    with make_pool(2) as pool:
        assert pool.map(_mask, range(4)) == [True] * 4


def test_an_interrupt_turned_into_sys_exit_by_a_library_is_still_an_interrupt():
    restore = interrupts.install()
    try:
        assert not interrupts.was_interrupt(SystemExit(1))
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            signal.pthread_sigmask(signal.SIG_BLOCK, set())  # a system call: the handler runs by now
        assert interrupts.was_interrupt(SystemExit(1))  # what Lightning's fit does with a Ctrl-C
    finally:
        restore()
