"""Gymnasium environments of mpc-clone.

``import mpc_clone.envs`` registers ``mpc_clone/Reach-v0`` (a lazy ``entry_point`` string: the
environment's module, and with it MuJoCo and the core, is imported only by ``gymnasium.make``)::

    import gymnasium as gym
    import mpc_clone.envs  # noqa: F401  (registers the id)

    env = gym.make("mpc_clone/Reach-v0", robot=None, protocol="paper", steps=150)

``gym.make("mpc_clone.envs:mpc_clone/Reach-v0", ...)`` does the import itself. Registration lives
here rather than in ``mpc_clone/__init__.py`` because importing Gymnasium costs about 0.25 s,
against about 1 ms for ``import mpc_clone``, and most uses of the package need no environment.
See :mod:`mpc_clone.envs.reach` for the observation layout, actions, rewards and ``info``.
"""

from __future__ import annotations

from typing import Any

from gymnasium.envs.registration import register, registry

REACH_ID = "mpc_clone/Reach-v0"

if REACH_ID not in registry:
    register(id=REACH_ID, entry_point="mpc_clone.envs.reach:ReachEnv")

__all__ = ["REACH_ID", "PolicyRunner", "ReachEnv", "split_observation"]


def __getattr__(name: str) -> Any:
    """``ReachEnv``, ``PolicyRunner`` and ``split_observation`` on first use (no MuJoCo import here)."""
    if name in ("ReachEnv", "PolicyRunner", "split_observation"):
        from mpc_clone.envs import reach

        return getattr(reach, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
