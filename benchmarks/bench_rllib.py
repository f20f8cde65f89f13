"""Sampling throughput of RLlib's env runners on ``train/rllib.py``'s task: env steps per second (each one
step of both arms) that 0 (the driver), 1 and 2 remote env runners sample together, with the policy in
the loop (exploration, RLlib's connectors, the safety callback), no learning.

    python benchmarks/bench_rllib.py --runners 0 1 2 --steps 4000

Each setting builds ``train.rllib``'s PPO config on a local Ray, samples once to warm up (numba kernels,
the first episodes' resets), then times ``--repeats`` calls of every env runner's ``sample`` running in
parallel (``EnvRunnerGroup.foreach_env_runner``), each of ``--steps`` env steps per runner. Prints a
table; the figures depend on the machine's load (``os.getloadavg`` is printed with them).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import tyro

from train import rllib


@dataclass
class Args:
    runners: tuple[int, ...] = (0, 1, 2)
    """env-runner counts to time (0: the driver's own env runner)"""
    steps: int = 4000
    """env steps each env runner samples per timed call"""
    repeats: int = 3
    """timed calls per setting (the best is reported, and the mean)"""
    num_envs_per_env_runner: int = 8
    """PettingZoo envs per env runner (train/rllib.py's default)"""
    num_cpus: int | None = None
    """CPUs of the local Ray (default: all)"""


def sample_rate(num_env_runners: int, args: Args) -> tuple[float, float]:
    """(best, mean) env steps per second of ``num_env_runners`` env runners sampling in parallel."""
    run = rllib.Args(num_env_runners=num_env_runners, num_envs_per_env_runner=args.num_envs_per_env_runner)
    agents = list(rllib.make_env(run.env_kwargs()).possible_agents)
    algo = rllib.build_config(run, agents).build_algo()
    group = algo.env_runner_group
    local = num_env_runners == 0

    def sample(runner):
        return sum(len(e) for e in runner.sample(num_timesteps=args.steps, explore=True))  # env steps

    try:
        group.foreach_env_runner(sample, local_env_runner=local)  # warm-up
        rates = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            steps = sum(group.foreach_env_runner(sample, local_env_runner=local))
            rates.append(steps / (time.perf_counter() - t0))
    finally:
        algo.stop()
    return max(rates), sum(rates) / len(rates)


def main(args: Args) -> list[dict]:
    import ray

    ray.init(num_cpus=args.num_cpus, include_dashboard=False, configure_logging=False, log_to_driver=False)
    rows = []
    try:
        for n in args.runners:
            best, mean = sample_rate(n, args)
            rows.append({"env_runners": n, "best": best, "mean": mean, "load": os.getloadavg()[0]})
            print(f"{n} env runner(s): {best:.0f} env steps/s best, {mean:.0f} mean "
                  f"(load average {rows[-1]['load']:.2f})", flush=True)
    finally:
        ray.shutdown()
    print(f"\n{os.cpu_count()} CPUs, {args.num_envs_per_env_runner} envs per runner, {args.steps} env steps per "
          "runner per call\n\n| env runners | env steps/s (best) | (mean) | load average |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['env_runners']} | {r['best']:.0f} | {r['mean']:.0f} | {r['load']:.2f} |")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
