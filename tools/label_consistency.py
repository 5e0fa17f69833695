"""Is a dataset's label a function of what a joint-goal policy sees? Two checks on expert data.

    .venv/bin/python tools/label_consistency.py DATA.h5 [--episodes 300] [--resolve 5 --every 10]

1. **Goal branch**: how many episodes end with the arm at the goal's joint configuration (the
   target sampler's IK answer, ``q_target``: the ``q_des`` of the ``joint_error`` input) rather
   than on another IK solution of the same Cartesian target. An episode that ends elsewhere
   labels ``q_des - q`` with actions that lead away from it: the same input, another answer.
2. **History**: the expert rebuilt from the header re-decides stored states cold (a fresh reset
   per state, no warm start, no earlier decisions), compared with the stored label. A difference
   beyond the float32 rounding of the stored state means the label depends on the episode's
   history, not on the state alone. Only for experts without internal state between decisions
   (the NMPC's warm start is such state; the offset-free observer's estimate is not re-derivable).

Measured on the NMPC's data (``generate --expert nmpc --dart-noise 0.5 --episodes 300 --seed 0``):
without the goal-posture term (``--expert-option goal_posture_weight=0``) 144 of 300 episodes
ended on another branch (3.3 rad away, median), while 75 cold re-solves matched the stored labels
to 0.006 % at most: the labels were functions of the state, towards another goal than the input's.
With the term (the default): 300 of 300 on the goal's branch, cold re-solves within 0.002 %.
"""

from __future__ import annotations

import argparse
from itertools import islice

import numpy as np

from mpc_clone.core.dataset import iter_episodes, validate
from mpc_clone.core.experts import target_of
from mpc_clone.core.experts.episode import label_states
from mpc_clone.core.experts.registry import expert_spec_from_header
from mpc_clone.core.robot import Robot

BRANCH_TOL = 0.1  # rad: the largest joint's distance to q_target that counts as the goal's branch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data")
    ap.add_argument("--episodes", type=int, default=300, help="episodes checked for the goal branch")
    ap.add_argument("--resolve", type=int, default=5, help="episodes whose states are re-decided cold (0: none)")
    ap.add_argument("--every", type=int, default=10, help="re-decide every k-th step of those episodes")
    a = ap.parse_args()
    header = validate(a.data).header
    episodes = list(islice(iter_episodes(a.data, check=False), a.episodes))
    robot = Robot.from_header(header)
    n = robot.n
    off = [float(np.abs(e.states[e.valid][-1, :n] - e.q_target).max()) for e in episodes]
    others = [d for d in off if d >= BRANCH_TOL]
    print(f"goal branch: {len(off) - len(others)} of {len(off)} episodes end within {BRANCH_TOL} rad of q_target"
          + (f" (the other {len(others)} end {np.median(others):.2f} rad away, median)" if others else ""))
    if not a.resolve:
        return
    spec = expert_spec_from_header(header)
    expert, sim = spec.make_expert(robot), spec.make_sim(robot)
    rel = []
    for e in episodes[: a.resolve]:
        states, actions = e.states.astype(float), e.actions.astype(float)
        target = target_of(e.targets[0].astype(float), e.q_target)
        for t in np.flatnonzero(e.valid)[:: a.every]:
            # one state per call: the expert is reset with it, so nothing of the episode before counts
            (u,), _ = label_states(expert, sim, target, states[t : t + 1], first_step=int(t))
            rel.append(float(np.abs(u - actions[t]).max() / max(np.abs(actions[t]).max(), 1e-9)))
    print(f"history: {len(rel)} stored states re-decided cold; |u_cold - label| / |label| (max norm):"
          f" median {np.median(rel):.3%}, p90 {np.percentile(rel, 90):.3%}, max {max(rel):.3%}")


if __name__ == "__main__":
    main()
