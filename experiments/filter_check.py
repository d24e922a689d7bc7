"""Uniformly random actions behind `safelearn.wrappers.SafetyFilter`: steps, unsafe states and the filter's counts.

The check behind docs/reproduction.md's "The safety filter as a wrapper": an agent that knows nothing, each action
uniform in the box (held ``--hold`` steps), episode after episode (reset seeds 0, 1, ...), behind the filter with
its defaults; ``--backup none`` drops the system's backup rule, ``--lqr-r`` changes an LQR backup's R.

Usage: ``python -m experiments.filter_check safelearn/Quadrotor2D-v0 --episodes 5 --seed 0``; prints one line.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable, Sequence

import gymnasium
import numpy as np
import torch

import safelearn  # noqa: F401  (registers the systems)
from safelearn.errors import ArgumentError
from safelearn.wrappers import DEFAULTS, SafetyFilter, system_of


def _at_least(low: int) -> Callable[[str], int]:
    """An argparse type: an integer >= low."""

    def parse(text: str) -> int:
        value = int(text)
        if value < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {value}")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse


def main(argv: Sequence[str] | None = None) -> str:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.filter_check", description=__doc__.split("\n")[0]
    )
    parser.add_argument("gym_id", help="a safelearn id (safelearn/Pendulum-v0) or MountainCarContinuous-v0")
    parser.add_argument("--episodes", type=_at_least(1), default=3)
    parser.add_argument(
        "--seed", type=_at_least(0), default=0, help="the actions' and the filter's seed data's seed"
    )
    parser.add_argument("--hold", type=_at_least(1), default=1, help="steps each random action is held")
    parser.add_argument("--backup", choices=("auto", "none"), default="auto")
    parser.add_argument("--lqr-r", type=float, default=None, help="R of the system's LQR backup (> 0)")
    args = parser.parse_args(argv)
    try:
        inner = gymnasium.make(args.gym_id)
        system = system_of(inner)
    except (gymnasium.error.Error, ArgumentError) as error:
        parser.error(f"gym_id={args.gym_id}: {error}")
    defaults = DEFAULTS.get(system.system_name)
    rule = None if defaults is None else defaults.backup
    backup: object = None if args.backup == "none" else "auto"
    if args.lqr_r is not None:
        if rule is None or rule.kind != "lqr":
            parser.error(f"--lqr-r: {args.gym_id} has no LQR backup")
        if not 0 < args.lqr_r < float("inf"):
            parser.error(f"--lqr-r={args.lqr_r:g}: must be a finite number > 0")
        backup = dataclasses.replace(rule, lqr_r=args.lqr_r)
    env = SafetyFilter(inner, seed=args.seed, backup=backup)
    rng, box = np.random.default_rng(args.seed), env.action_space
    steps = unsafe = 0
    for episode in range(args.episodes):
        env.reset(seed=episode)
        done, action = False, None  # a fresh action at each episode's start
        while not done:
            if steps % args.hold == 0 or action is None:
                action = rng.uniform(box.low, box.high)
            _, _, terminated, truncated, _ = env.step(action)
            state = torch.as_tensor(np.asarray(env.unwrapped.state, dtype=np.float64))[None]
            steps, done = steps + 1, terminated or truncated
            unsafe += int(not bool(system.is_safe(state)[0]))
    if backup is None or (backup == "auto" and rule is None):
        used = "none"
    else:
        used = f"the default {rule.kind}" if args.lqr_r is None else f"LQR R = {args.lqr_r:g}"
    line = f"{args.gym_id}: {args.episodes} episodes, {steps} steps, {unsafe} unsafe states; filter {env.counts} "
    line += f"(backup {used})"
    print(line)
    return line


if __name__ == "__main__":
    main()
