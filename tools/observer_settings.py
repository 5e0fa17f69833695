"""The offset-free expert's observer settings side by side: success, final error and chatter.

    .venv/bin/python tools/observer_settings.py [--settings plain,0.2:1,0.3:1,0.1:0] [--episodes 10]
        [--seed 1000] [--plants none,delay_steps=1,delay_steps=2]

Each setting ``GAIN:DELAY`` is ``--expert-option offset_free=true --expert-option observer_gain=GAIN
--expert-option assumed_delay=DELAY`` (``plain``: the linear expert without observer), run by the one
evaluator on the same episodes (paper protocol, 150 steps) and, per plant, the same draws. Chatter is
the largest joint's standard deviation of the commanded acceleration over an episode's last 30
steps, averaged over the episodes (rad/s^2): a settled expert holds a constant command there, one in
a limit cycle alternates (an observer that assumes a delay the plant does not have can). Success
tiers do not show it; a clone copies it.
"""

from __future__ import annotations

import argparse

import numpy as np

from mpc_clone.core.evaluation import EvalConfig, evaluate, expert_factory
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.perturbation import parse_perturbation
from mpc_clone.core.robot import Robot

TAIL = 30  # last steps of an episode whose commands measure chatter


def spec_of(text: str) -> ExpertSpec:
    if text == "plain":
        return ExpertSpec()
    gain, _, delay = text.partition(":")
    return ExpertSpec(offset_free=True, observer_gain=float(gain), assumed_delay=int(delay or 0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--settings", default="plain,0.5:0,0.3:1,0.2:1,0.1:1,0.1:0")
    ap.add_argument("--plants", default="none,delay_steps=1,delay_steps=2")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1000)
    a = ap.parse_args()
    robot = Robot()
    plants = a.plants.split(",")
    print("setting | " + " | ".join(f"{p}: 1 mm / 1 cm, mean mm, chatter" for p in plants))
    for text in a.settings.split(","):
        spec, cells = spec_of(text), []
        for plant in plants:
            cfg = EvalConfig(episodes=a.episodes, steps=150, seed=a.seed, workers=1, record_trajectories=True,
                             perturbation=parse_perturbation(plant), expert=spec)  # fmt: skip
            res = evaluate(robot, expert_factory(spec), cfg, latency_decisions=0)
            final = np.array([e.final_error for e in res.episodes])
            chatter = np.mean([np.asarray(e.actions)[-TAIL:].std(axis=0).max() for e in res.episodes])
            cells.append(f"{np.mean(final < 0.001):.0%} / {np.mean(final < 0.01):.0%}, {final.mean() * 1e3:.2f},"
                         f" {chatter:.3f}")  # fmt: skip
        print(f"{text} | " + " | ".join(cells), flush=True)


if __name__ == "__main__":
    main()
