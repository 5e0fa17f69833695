"""mpc-clone: behaviour cloning of an IK + MPC expert for MuJoCo arms."""

__version__ = "0.1.0"
