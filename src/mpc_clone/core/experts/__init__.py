"""Experts: one protocol for every controller the pipeline clones.

* :mod:`.protocol` what an expert (``reset(target)``, ``act(sim) -> Decision``) and an expert spec
  (``make_expert``, ``make_sim``, ``to_dict``, ``fingerprint``, ``closed_loop_cost``...) offer;
* :mod:`.episode` the closed-loop episode of any expert (generation, DART) and the labels of
  given states (relabelling, DAgger);
* :mod:`.user` a user's own controller, named by import path (``package.module:factory`` or
  ``path/to/file.py:factory``);
* :mod:`.registry` the one dispatcher: any spec from its record (a dataset header, a manifest) or
  from the ``--expert`` flag.

The implementations of the built-in kinds live beside the solvers they wrap:
:mod:`mpc_clone.core.expert` (IK + linear MPC) and :mod:`mpc_clone.core.nmpc_expert` (the NMPC).
Only the protocol is re-exported here (the implementations import it, so this package must not
import them).
"""

from mpc_clone.core.experts.protocol import (
    ClosedLoopCost,
    Decision,
    ExpertError,
    ExpertProtocol,
    ExpertSpecProtocol,
    Target,
    check_action,
    joint_goal,
    preflight,
    target_of,
)

__all__ = [
    "ClosedLoopCost",
    "Decision",
    "ExpertError",
    "ExpertProtocol",
    "ExpertSpecProtocol",
    "Target",
    "check_action",
    "joint_goal",
    "preflight",
    "target_of",
]
