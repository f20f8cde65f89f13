"""Multi-agent PPO with BenchMARL (MAPPO, or IPPO) on ``apf_envs.planar_arms_v0``: each arm an
agent of one group, one shared policy (``--no-share-policy``: one per arm), the env through
BenchMARL's task ``apf_envs.benchmarl.PlanarArmsTask`` (TorchRL's PettingZoo wrapper).

The task is the SB3 scripts' (``train.common.TaskArgs``: crossing goals, bases 2.5 m apart,
arms ending together); the learner settings are BenchMARL's own defaults for MAPPO/IPPO
(``benchmarl/conf/algorithm/*.yaml``, ``base_experiment.yaml``) except where an option
below sets them. Writes BenchMARL's run folder (csv logs, checkpoints, marl-eval json) and,
as the SB3 scripts do, ``args.json`` and ``safety.json`` (every collected agent step:
collisions, exact overlaps, the smallest exact clearance; and the last evaluation's).

    python -m train.benchmarl --algorithm mappo --shield apf --max-frames 1000000
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from apf_envs.benchmarl import PlanarArmsTask, safety_counts  # raises naming the marl extra if it is missing
from benchmarl.algorithms import IppoConfig, MappoConfig
from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.experiment.callback import Callback
from benchmarl.models.mlp import MlpConfig
from train.common import SafetyCounter, TaskArgs


@dataclass
class Args(TaskArgs):
    algorithm: Literal["mappo", "ippo"] = "mappo"
    """MAPPO (centralized critic on the global state) or IPPO (each arm's own critic input)"""
    share_policy: bool = True
    """one policy for every arm (parameter sharing); False: one per arm"""
    seed: int = 0
    """seed of the envs, the policy and BenchMARL"""
    max_frames: int = 1_000_000
    """env steps to train for (a frame is one step of one env, all arms)"""
    frames_per_batch: int = 6000
    """env steps collected per iteration (BenchMARL's on_policy_collected_frames_per_batch)"""
    n_envs: int = 10
    """envs stepped in series per collection (on_policy_n_envs_per_worker)"""
    minibatch_iters: int = 45
    """minibatch updates per iteration (on_policy_n_minibatch_iters)"""
    minibatch_size: int = 400
    """env steps per minibatch (on_policy_minibatch_size)"""
    lr: float = 5e-5
    """Adam learning rate (BenchMARL's default)"""
    gamma: float = 0.99
    """discount factor"""
    evaluation_interval: int = 120_000
    """env steps between evaluations (a multiple of frames_per_batch); 0: no evaluation"""
    evaluation_episodes: int = 10
    """episodes per evaluation"""
    checkpoint_interval: int = 0
    """env steps between BenchMARL checkpoints (a multiple of frames_per_batch; 0: only at the end)"""
    run_dir: str | None = None
    """where the run goes (default runs/benchmarl_<algorithm>_<shield>_s<seed>)"""
    loggers: tuple[str, ...] = ("csv",)
    """BenchMARL loggers: csv, tensorboard, wandb, mlflow"""
    render: bool = False
    """render evaluation episodes into BenchMARL's video logs (needs torchvision, and the render extra)"""
    torch_threads: int = 1
    """torch CPU threads"""


def check_args(args: Args) -> None:
    """Refuse settings BenchMARL would reject late (or silently round), saying what is accepted."""
    for name in ("max_frames", "frames_per_batch", "n_envs", "minibatch_iters", "minibatch_size",
                 "evaluation_episodes", "torch_threads"):
        v = getattr(args, name)
        if not (isinstance(v, int) and v >= 1):
            raise ValueError(f"--{name.replace('_', '-')} must be an integer >= 1, got {v!r}")
    for name in ("evaluation_interval", "checkpoint_interval"):
        v = getattr(args, name)
        if not (isinstance(v, int) and v >= 0 and v % args.frames_per_batch == 0):
            raise ValueError(f"--{name.replace('_', '-')} must be 0 or a multiple of --frames-per-batch "
                             f"({args.frames_per_batch}), got {v!r}")
    if args.frames_per_batch % args.n_envs:
        raise ValueError(f"--frames-per-batch ({args.frames_per_batch}) must be a multiple of --n-envs "
                         f"({args.n_envs}): each env collects the same number of steps")
    if args.minibatch_size > args.frames_per_batch:
        raise ValueError(f"--minibatch-size ({args.minibatch_size}) must be at most --frames-per-batch "
                         f"({args.frames_per_batch})")
    if not (math.isfinite(args.lr) and args.lr > 0 and 0 < args.gamma <= 1):
        raise ValueError(f"--lr must be > 0 and --gamma in (0, 1], got {args.lr!r}, {args.gamma!r}")


class SafetyCallback(Callback):
    """Adds ``safety_counts`` of every collected batch to a ``train.common.SafetyCounter`` (the SB3
    and RLlib scripts' counter), and keeps the last evaluation's in another."""

    def __init__(self):
        super().__init__()
        self.train = SafetyCounter()
        self.evaluation = None

    def on_batch_collected(self, batch):
        self.train.merge(safety_counts(batch))

    def on_evaluation_end(self, rollouts):
        self.evaluation = SafetyCounter()
        for rollout in rollouts:
            self.evaluation.merge(safety_counts(rollout))


def build_experiment(args: Args, run_dir: Path):
    """The BenchMARL ``Experiment`` of ``args`` (and the safety callback that counts every
    collected step), writing into ``run_dir``."""
    run_dir.mkdir(parents=True, exist_ok=True)
    kwargs = args.env_kwargs()
    task = PlanarArmsTask[kwargs.pop("task").upper()].get_task(kwargs)
    config = ExperimentConfig.get_from_yaml()
    config.save_folder = str(run_dir)
    config.max_n_frames = args.max_frames
    config.on_policy_collected_frames_per_batch = args.frames_per_batch
    config.on_policy_n_envs_per_worker = args.n_envs
    config.on_policy_n_minibatch_iters = args.minibatch_iters
    config.on_policy_minibatch_size = args.minibatch_size
    config.lr, config.gamma = args.lr, args.gamma
    config.share_policy_params = args.share_policy
    config.evaluation = args.evaluation_interval > 0
    config.evaluation_interval = args.evaluation_interval or args.frames_per_batch
    config.evaluation_episodes = args.evaluation_episodes
    config.checkpoint_interval = args.checkpoint_interval
    config.checkpoint_at_end = True
    config.loggers = list(args.loggers)
    config.render = args.render
    algorithm = (MappoConfig if args.algorithm == "mappo" else IppoConfig).get_from_yaml()
    callback = SafetyCallback()
    experiment = Experiment(task=task, algorithm_config=algorithm, model_config=MlpConfig.get_from_yaml(),
                            critic_model_config=MlpConfig.get_from_yaml(), seed=args.seed, config=config,
                            callbacks=[callback])
    return experiment, callback


def main(args: Args) -> dict:
    """Train; write BenchMARL's run folder, ``args.json`` and ``safety.json`` into the run dir;
    returns the safety summary (``steps`` and the counts are agent steps, one per arm)."""
    import torch

    check_args(args)
    torch.set_num_threads(args.torch_threads)
    run_dir = Path(args.run_dir or f"runs/benchmarl_{args.algorithm}_{args.shield}_s{args.seed}")
    experiment, callback = build_experiment(args, run_dir)
    record = {"algo": f"benchmarl_{args.algorithm}", "form": "shared" if args.share_policy else "per_arm",
              "args": dataclasses.asdict(args), "env_kwargs": args.env_kwargs(),
              "benchmarl_folder": str(experiment.folder_name)}
    (run_dir / "args.json").write_text(json.dumps(record, indent=2) + "\n")
    start = time.perf_counter()
    experiment.run()
    summary = {**callback.train.summary(), "frames": int(experiment.total_frames),
               "iterations": int(experiment.n_iters_performed), "wall_s": round(time.perf_counter() - start, 1),
               "evaluation": callback.evaluation.summary() if callback.evaluation is not None else None}
    (run_dir / "safety.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


if __name__ == "__main__":
    main(tyro.cli(Args))
