"""Run an exported mpc-clone policy through the Gymnasium environment ``mpc_clone/Reach-v0``.

    python examples/gym_rollout.py exports/mlp_deep --episodes 5 --seed 0

The export folder (written by ``mpc-clone export``) carries the arm (``robot.json``) and the
expert it was trained against (``manifest.json``), so the environment simulates the same plant as
``mpc-clone evaluate --policy exports/mlp_deep``; episode ``i`` of ``--seed`` is the evaluator's
episode ``i`` of that seed, and the final errors printed here are the evaluator's. Pass
``expert`` instead of a folder to run the IK + MPC expert on the paper's arm.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import mpc_clone.envs  # noqa: F401  (registers mpc_clone/Reach-v0)
from mpc_clone.core.exported import export_robot, load_exported, manifest_expert, read_manifest
from mpc_clone.envs import PolicyRunner


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policy", help="an export folder (or one of its files), or 'expert'")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--protocol", default="paper", choices=("paper", "random-start"))
    args = parser.parse_args()

    robot, expert, policy = None, None, None
    if args.policy != "expert":
        manifest, folder = read_manifest(args.policy)
        policy = load_exported(args.policy)  # the NumPy runtime of a folder (a file's suffix picks another)
        robot, expert = export_robot(folder), manifest_expert(manifest)  # no robot.json: the paper's arm
    env = gym.make("mpc_clone/Reach-v0", robot=robot, expert=expert, steps=args.steps, protocol=args.protocol)
    n = env.unwrapped.robot.n
    act = PolicyRunner(policy, n) if policy is not None else None
    finals = []
    for i in range(args.episodes):
        obs, info = env.reset(seed=args.seed) if i == 0 else env.reset()
        if act is not None:
            act.reset(obs)
        done, ret = False, 0.0
        while not done:
            action = act(obs) if act is not None else env.unwrapped.expert_action()
            obs, reward, terminated, truncated, info = env.step(action)
            ret += reward
            done = terminated or truncated
        finals.append(info["final_error_m"])
        tiers = " ".join(f"{float(k) * 100:g}cm:{'y' if ok else 'n'}" for k, ok in info["success"].items())
        print(f"episode {info['episode']}: final error {100 * info['final_error_m']:.4f} cm, return {ret:.3f}, {tiers}")
    print(f"mean final error {100 * float(np.mean(finals)):.4f} cm over {len(finals)} episodes (seed {args.seed})")


if __name__ == "__main__":
    main()
