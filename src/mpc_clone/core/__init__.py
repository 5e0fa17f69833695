"""Robotics core: robot, IK, MPC, simulation, targets, expert. Imports neither Lightning nor MLflow."""
