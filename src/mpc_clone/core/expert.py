"""The IK + MPC expert: IK once per target, MPC every control step, run in closed loop.

The expert's action is the MPC output ``u`` (what a policy learns); the simulation turns it into
a joint torque according to its actuation mode. The MPC's torque constraint is set from the
current state every step, so the labels are feasible for the actuators.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpc_clone.core.ik import IKParams, IKResult, IKSolver
from mpc_clone.core.mpc import LinearMPC, MPCParams
from mpc_clone.core.robot import Robot
from mpc_clone.core.sim import ArmSim


@dataclass
class Decision:
    u: np.ndarray
    solved: bool
    solve_time_s: float


class Expert:
    """IK + MPC controller for one arm.

    Args:
        robot: the arm.
        actuation: the simulation's actuation mode (decides the MPC's torque constraint).
        ik_params: IK settings (paper values by default).
        mpc_params: MPC settings (paper values by default).
        mpc: an MPC object with the :class:`LinearMPC` ``solve``/``reset`` interface, e.g. the
            paper-style :class:`~mpc_clone.core.mpc_reference.ReferenceMPC`.
    """

    def __init__(
        self,
        robot: Robot,
        ik_params: IKParams | None = None,
        mpc_params: MPCParams | None = None,
        mpc: object | None = None,
    ):
        self.robot = robot
        self.ik = IKSolver(robot, ik_params)
        self.mpc_params = mpc_params or MPCParams()
        self.mpc = mpc if mpc is not None else LinearMPC(robot.n, self.mpc_params)
        self.q_des: np.ndarray | None = None

    def set_joint_target(self, q_des: np.ndarray) -> None:
        self.q_des = np.asarray(q_des, dtype=float)
        self.mpc.reset()

    def set_target(self, p_des: np.ndarray) -> IKResult:
        """IK for ``p_des`` from the canonical start; the caller must check ``converged``."""
        res = self.ik.solve(p_des)
        self.set_joint_target(res.q)
        return res

    def act(self, sim: ArmSim) -> Decision:
        """One MPC decision at the simulation's current state."""
        if self.q_des is None:
            raise RuntimeError("Expert.act called before set_target")
        x0 = sim.state()
        x_ref = np.concatenate([self.q_des, np.zeros(self.robot.n)])
        tmap, lo, hi = sim.torque_bounds()
        sol = self.mpc.solve(x0, x_ref, tmap, lo, hi)
        u = sol.u if sol.solved else np.zeros(self.robot.n)  # unsolved: hold (compensation only)
        return Decision(u=u, solved=sol.solved, solve_time_s=sol.solve_time_s)


@dataclass
class Trajectory:
    """One expert episode; arrays are per control step (T = steps run)."""

    states: np.ndarray  # (T, 2n) [q, qd] before the decision
    targets: np.ndarray  # (T, 3)
    actions: np.ndarray  # (T, n) MPC output u (zero where unsolved)
    torques: np.ndarray  # (T, n) mean applied joint torque over the period
    ee_pos: np.ndarray  # (T, 3) end-effector position before the decision
    solved: np.ndarray  # (T,) bool
    solve_time_s: np.ndarray  # (T,)
    saturated: np.ndarray  # (T,) clamped (joint, substep) pairs
    final_ee_pos: np.ndarray  # (3,) after the last step
    final_error: float  # |p_des - final_ee_pos|
    reached: bool  # ever inside the stop tolerance (2 cm by default)
    unstable: bool
    ik: IKResult

    def __len__(self) -> int:
        return len(self.states)


def run_expert_episode(
    expert: Expert,
    sim: ArmSim,
    target: np.ndarray,
    q0: np.ndarray,
    qd0: np.ndarray | None = None,
    steps: int = 150,
    stop_tol: float | None = None,
    reach_tol: float = 0.02,
    ik: IKResult | None = None,
) -> Trajectory:
    """Run the expert from ``(q0, qd0)`` towards ``target``.

    Args:
        expert: the controller.
        sim: the simulation (reset here).
        target: Cartesian target (3,).
        q0: initial joint angles.
        qd0: initial joint velocities (zero when ``None``).
        steps: control steps at most.
        stop_tol: stop at the first step whose end-effector error is below this (the paper's
            profile uses 0.02); run the full horizon when ``None``.
        reach_tol: tolerance of the ``reached`` flag.
        ik: an IK answer already computed for ``target`` (the samplers compute one).
    """
    n = expert.robot.n
    target = np.asarray(target, dtype=float)
    if ik is None:
        ik = expert.set_target(target)
    else:
        expert.set_joint_target(ik.q)
    sim.reset(q0, qd0)
    states = np.zeros((steps, 2 * n))
    actions = np.zeros((steps, n))
    torques = np.zeros((steps, n))
    ee = np.zeros((steps, 3))
    solved = np.zeros(steps, dtype=bool)
    solve_time = np.zeros(steps)
    saturated = np.zeros(steps, dtype=np.int32)
    reached, unstable, t = False, False, 0
    for t in range(steps):
        states[t] = sim.state()
        ee[t] = sim.ee_pos()
        err = float(np.linalg.norm(target - ee[t]))
        reached |= err < reach_tol
        if stop_tol is not None and err < stop_tol:
            break
        dec = expert.act(sim)
        actions[t], solved[t], solve_time[t] = dec.u, dec.solved, dec.solve_time_s
        info = sim.step(dec.u)
        torques[t], saturated[t] = info.torque, info.saturated
        if info.unstable:
            unstable = True
            t += 1
            break
    else:
        t = steps
    final = sim.ee_pos()
    final_error = float(np.linalg.norm(target - final))
    reached |= final_error < reach_tol
    return Trajectory(
        states=states[:t],
        targets=np.tile(target, (t, 1)),
        actions=actions[:t],
        torques=torques[:t],
        ee_pos=ee[:t],
        solved=solved[:t],
        solve_time_s=solve_time[:t],
        saturated=saturated[:t],
        final_ee_pos=final,
        final_error=final_error,
        reached=reached,
        unstable=unstable,
        ik=ik,
    )
