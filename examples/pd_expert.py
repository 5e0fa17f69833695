"""Your own controller as mpc-clone's expert: a joint-space PD with gravity compensation.

    mpc-clone generate --expert examples/pd_expert.py:make_pd --expert-option kp=30 \\
        --out data/pd.h5 --episodes 200 --seed 0

``make_pd(robot, **options)`` returns the controller; mpc-clone calls ``reset(target)`` at the start
of every episode and ``act(sim)`` every control step, and records the options and a hash of this
file in the dataset. A PD on the joint error to the target's IK answer, gravity compensated by the
plant (it adds ``qfrc_bias``), kept inside the torque the actuators can give now
(``sim.torque_bounds()``). Its action is in the plant's units: by default ``computed_torque`` (a
joint acceleration), with ``--actuation bias`` the torque beyond gravity and Coriolis.
"""

import numpy as np


class JointPD:
    def __init__(self, robot, kp: float = 25.0, kd: float | None = None):
        self.n, self.kp = robot.n, float(kp)
        self.kd = 2.0 * np.sqrt(self.kp) if kd is None else float(kd)  # critically damped on q'' = u
        self.q_des = np.zeros(robot.n)

    def reset(self, target):
        self.q_des = np.asarray(target.ik.q, dtype=float)  # target.position is the Cartesian goal

    def act(self, sim):
        x = sim.state()
        acc = self.kp * (self.q_des - x[: self.n]) - self.kd * x[self.n :]  # PD on the joint error
        tmap, lo, hi = sim.torque_bounds()  # lo <= T u <= hi keeps every actuator inside its limits
        if sim.actuation == "bias":  # u: the torque beyond gravity and Coriolis (the plant adds those)
            return np.clip(sim.mass_matrix() @ acc, lo, hi)
        return np.linalg.solve(tmap, np.clip(tmap @ acc, lo, hi))  # u: the joint acceleration, T = M(q)


def make_pd(robot, kp: float = 25.0, kd: float | None = None) -> JointPD:
    return JointPD(robot, kp, kd)
