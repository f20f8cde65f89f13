"""Env speed (a benchmark, not a test): run ``python benchmarks/bench_envs.py``.

Prints env steps per second of the PettingZoo parallel env and the Gymnasium env, with the
exact audit on and off, for the PD agent (action 0, the paper task) and for uniform random
actions (the random task), and where the time goes (integrator steps per env step,
rejected ones included). One env step is one control period (ctrl_dt = 0.01 s).
"""

from __future__ import annotations

import argparse
import platform
import time

import gymnasium as gym
import numpy as np

import apf_envs  # noqa: F401 - registers the Gymnasium ids
from apf_envs import planar_arms_v0


def _run(env, step, steps, seed, reset):
    rng = np.random.default_rng(seed)
    reset(env, seed)
    sim_steps = 0
    start = time.perf_counter()
    for _ in range(steps):
        done, info = step(env, rng)
        sim_steps += info["integrator_steps"] + info["rejected_steps"]
        if done:
            reset(env, seed)
    return steps / (time.perf_counter() - start), sim_steps / steps


def gym_case(agent, audit, steps, seed):
    task = "paper" if agent == "pd" else "random"
    env = gym.make("apf_envs/PlanarArms-v0", task=task, exact_audit=audit)

    def reset(e, s):
        e.reset(seed=s)

    def step(e, rng):
        a = np.zeros(8, np.float32) if agent == "pd" else rng.uniform(-1, 1, 8).astype(np.float32)
        _, _, term, trunc, info = e.step(a)
        return term or trunc, info

    return _run(env, step, steps, seed, reset)


def parallel_case(agent, audit, steps, seed):
    task = "paper" if agent == "pd" else "random"
    env = planar_arms_v0.parallel_env(task=task, exact_audit=audit)

    def reset(e, s):
        e.reset(seed=s)

    def step(e, rng):
        actions = {a: np.zeros(4) if agent == "pd" else rng.uniform(-1, 1, 4) for a in e.agents}
        _, _, term, trunc, info = e.step(actions)
        done = not e.agents
        return done, next(iter(info.values()))

    return _run(env, step, steps, seed, reset)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=600, help="env steps per case (default 600)")
    args = parser.parse_args(argv)
    print(f"# apf-envs env speed, {platform.processor() or platform.machine()}, numpy {np.__version__}")
    print("| API | agent (task) | exact audit | env steps/s | simulated s per wall s | integrator steps per env step (accepted + rejected) |")
    print("|---|---|---|---|---|---|")
    for name, case in (("PettingZoo parallel", parallel_case), ("Gymnasium", gym_case)):
        for agent in ("pd", "random"):
            for audit in (True, False):
                rate, per_step = case(agent, audit, args.steps, seed=0)
                label = "PD (paper)" if agent == "pd" else "random (random)"
                print(f"| {name} | {label} | {'on' if audit else 'off'} | {rate:.0f} | {rate * 0.01:.2f} | {per_step:.1f} |")


if __name__ == "__main__":
    main()
