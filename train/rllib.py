"""Multi-agent PPO with Ray RLlib (new API stack) on the PettingZoo parallel env, on one machine or a
Ray cluster: ``apf_envs.planar_arms_v0.parallel_env`` through RLlib's ``ParallelPettingZooEnv``.

    python -m train.rllib --shield apf --total-timesteps 3002368                 # local Ray
    python -m train.rllib --policy per-arm                                       # one module per arm
    python -m train.rllib --address HEAD:6379 --num-env-runners 8 --num-learners 2   # a cluster
    python -m train.rllib --resume runs/rllib_shared_apf_s0                      # continue a killed run
    python -m train.rllib --resume runs/rllib_shared_apf_s0 --export             # its last checkpoint, to evaluate

``--policy shared`` (default) trains one RLModule that every arm plays with its own observation
(parameter sharing, as train/ppo_shared.py); ``--policy per-arm`` one module per agent. The task is
``TaskArgs``' (the SB3 rows' task). Every env step of every env runner feeds ``SafetyCounter``
(``train/common.py``, one entry per env step: the arms' infos folded as the Gymnasium env folds
them, ``INFO_COMBINE``), through ``SafetyCallbacks``; the per-iteration counts go to
``progress.csv`` and their totals to ``safety.json``, as the SB3 scripts write them. Steps are
env steps (one step of every arm of one env; RLlib's ``num_env_steps_sampled``): a run's budget
``--total-timesteps`` is reached when the counter has seen that many.

Checkpoints (``checkpoints/checkpoint_<iteration>``) every ``--checkpoint-every`` iterations and at
the end; each gets the counter totals written into it last (``safety_state.json``), which marks it
complete. ``--resume RUN_DIR`` restores the last complete checkpoint, the counter totals and
``progress.csv`` up to it, and continues with the run's saved arguments (only ``--address`` and
``--num-cpus`` are taken from the command line): a killed run loses at most ``--checkpoint-every``
iterations.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro
from pettingzoo.utils import BaseParallelWrapper

from agents.rllib import COMPLETE_MARK, MODULE_DIR, SHARED_POLICY, complete_checkpoints, last_complete
from apf_envs._optional import require
from apf_envs.envs.core import INFO_COMBINE, PY_FOLDS
from train.common import SafetyCounter, TaskArgs

ALGO = "rllib_ppo"
ENV_NAME = "apf_envs_planar_arms_v0"
_FOLDS = PY_FOLDS
PROGRESS_COLUMNS = ("iteration", "env_steps", "wall_s", "env_steps_per_s", "episode_return_mean",
                    "episode_len_mean", "episodes", "success_rate", "collisions", "overlaps", "min_exact_clearance",
                    "shield_active_fraction", "total_collisions", "total_overlaps", "total_min_exact_clearance",
                    "rllib_env_steps_sampled", "rllib_agent_steps_sampled", "policy_loss", "vf_loss", "entropy",
                    "mean_kl")


@dataclass
class Args(TaskArgs):
    policy: Literal["shared", "per-arm"] = "shared"
    """"shared": one module for every arm (parameter sharing); "per-arm": one module per agent"""
    seed: int = 0
    """seed of RLlib (its envs, each env runner's from it, and the modules)"""
    total_timesteps: int = 3_002_368
    """env steps to train for (every env runner together; each is one step of every arm), as train/ppo.py's
    total_timesteps (results/ppo_apf: 3,002,368 = 733 rollouts of 4096)"""
    run_dir: str | None = None
    """where args.json, progress.csv, safety.json, checkpoints/ and rl_module/ go (default
    runs/rllib_<policy>_<shield>_s<seed>)"""
    resume: str | None = None
    """continue the run in this directory from its last complete checkpoint, with its saved arguments"""
    checkpoint_every: int = 10
    """save a checkpoint every this many iterations (and at the end); a killed run loses at most this many"""
    address: str | None = None
    """join a running Ray cluster at HOST:PORT (the head's GCS port, `ray start --head --port=6379`) or "auto";
    default: start a local Ray on this machine"""
    num_cpus: int | None = None
    """local Ray only: CPUs Ray may use (default: all of this machine's)"""
    export: bool = False
    """with --resume: write safety.json and rl_module/ from the last complete checkpoint and stop, without Ray
    (to evaluate a run that is still going or was stopped before its budget)"""
    connect_timeout_s: float = 10.0
    """--address only: how long to wait for the head's port to answer [s]"""
    num_env_runners: int = 0
    """remote env-runner actors sampling in parallel (0: the driver samples; best on one small machine)"""
    num_envs_per_env_runner: int = 8
    """PettingZoo envs each env runner steps as one vector env (batched forward passes)"""
    num_learners: int = 0
    """remote learner actors (data-parallel updates; 0: the driver learns)"""
    num_gpus_per_learner: float = 0.0
    """GPUs per learner (0: CPU; with num_learners 0, 1 puts the driver's learner on a GPU)"""
    train_batch_size: int = 4096
    """env steps per iteration (train/ppo.py: num_envs 16 x n_steps 256); each update sees this many steps of
    every arm"""
    minibatch_size: int = 256
    """minibatch size [agent steps], as train/ppo.py's batch_size"""
    num_epochs: int = 10
    """epochs over each iteration's batch"""
    lr: float = 3e-4
    """Adam step size"""
    gamma: float = 0.99
    """discount per control period"""
    lambda_: float = 0.95
    """GAE lambda"""
    clip_param: float = 0.2
    """PPO clip range"""
    entropy_coeff: float = 0.0
    """entropy bonus"""
    normalize_reward: bool = True
    """scale rewards by a running estimate of the discounted return's std (``ReturnScaled``), as train/ppo.py's
    VecNormalize; results/rllib_apf, trained without it, did not learn (its policy's entropy collapsed)"""
    vf_loss_coeff: float = 0.5
    """value loss weight (SB3's vf_coef)"""
    grad_clip: float = 0.5
    """global gradient-norm clip (SB3's max_grad_norm)"""
    log_std_init: float = -1.0
    """initial log std of the Gaussian policy (state-independent, as SB3's)"""
    hiddens: tuple[int, ...] = (128, 128)
    """hidden layers of the policy and of the (separate) value network"""
    activation: str = "tanh"
    """hidden activation (SB3's MlpPolicy: tanh)"""
    sb3_init: bool = True
    """initialize the networks as SB3 does (orthogonal; the policy's output of gain 0.01, so the untrained
    policy is the PD law plus noise); else RLlib's default init"""
    torch_threads: int = 1
    """torch CPU threads of the driver"""

    def resolved_run_dir(self) -> Path:
        return Path(self.run_dir or f"runs/rllib_{self.policy}_{self.shield}_s{self.seed}")


class RLlibError(RuntimeError):
    """A run cannot start or resume; the message says why and what to do."""


# -- the safety counter on RLlib's env runners ------------------------------------------------------------

def env_info(arm_infos: dict) -> dict:
    """One env-level info of one env step from its arms' infos, folded as ``apf_envs/PlanarArms-v0``
    folds them (``INFO_COMBINE``: cost max, exact clearance min, success all, flags any)."""
    arms = list(arm_infos.values())
    return {key: _FOLDS[fold](a[key] for a in arms) for key, fold in INFO_COMBINE.items() if key in arms[0]}


def safety_callbacks_class():
    """``SafetyCallbacks``, RLlib's ``RLlibCallback`` feeding a ``SafetyCounter`` on each env runner.

    ``on_episode_step`` (called by ``MultiAgentEnvRunner`` after every env step of every sub-env,
    the last step of an episode included, the reset not) feeds the step's folded info and whether the
    episode ended; ``on_sample_end`` logs the counts of that ``sample()`` call to the runner's
    MetricsLogger (``safety/<count>``: sums, and ``min_exact_clearance`` a min) and starts a new
    counter. The algorithm reduces those over every env runner into each iteration's result
    (``result["env_runners"]["safety"]``)."""
    from ray.rllib.callbacks.callbacks import RLlibCallback

    class SafetyCallbacks(RLlibCallback):
        def __init__(self):
            super().__init__()
            self.counter = SafetyCounter()

        def on_episode_step(self, *, episode, **kwargs) -> None:
            self.counter.update([env_info(episode.get_infos(-1))], [episode.is_done])

        def on_sample_end(self, *, metrics_logger=None, **kwargs) -> None:
            counts, self.counter = self.counter.counts(), SafetyCounter()
            if metrics_logger is None:
                return
            for key, value in counts.items():
                metrics_logger.log_value(("safety", key), value, reduce="min" if key == "min_exact_clearance" else
                                         "sum")

    return SafetyCallbacks


# -- Ray, the config, the algorithm ---------------------------------------------------------------------

def parse_address(address: str) -> tuple[str, int]:
    """(host, port) of "HOST:PORT"; ``ValueError`` saying the accepted form otherwise."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--address must be HOST:PORT (the Ray head's GCS port, e.g. 10.0.0.1:6379) or 'auto', "
                         f"got {address!r}")
    return host, int(port)


def use_cluster_token(environ=os.environ, home: Path | None = None) -> bool:
    """Set ``RAY_AUTH_MODE=token`` in ``environ`` where it is unset and a Ray auth token is at hand
    (``RAY_AUTH_TOKEN``, ``RAY_AUTH_TOKEN_PATH`` or ``~/.ray/auth_token``); returns whether it did.

    Ray 2.60 clusters started by ``ray start --head`` require token authentication by default,
    but a driver joining one with ``ray.init(address=...)`` sends the token only in token mode."""
    if "RAY_AUTH_MODE" in environ:
        return False
    home = Path.home() if home is None else home
    if "RAY_AUTH_TOKEN" in environ or "RAY_AUTH_TOKEN_PATH" in environ or (home / ".ray" / "auth_token").is_file():
        environ["RAY_AUTH_MODE"] = "token"
        return True
    return False


def init_ray(args: Args):
    """Start a local Ray (no dashboard) or join the cluster at ``args.address`` (its port checked first, within
    ``connect_timeout_s``); reuse a Ray already initialized in this process (tests share one session)."""
    ray = require("ray", "rllib", "RLlib training")
    require("ray.rllib", "rllib", "RLlib training")
    if args.address not in (None, "auto"):
        host, port = parse_address(args.address)
        try:
            socket.create_connection((host, port), timeout=args.connect_timeout_s).close()
        except OSError as err:
            raise RLlibError(
                f"cannot reach a Ray cluster at {args.address} within {args.connect_timeout_s:g} s ({err}). Start its "
                f"head there with `ray start --head --port={port}` (workers: `ray start --address={host}:{port}`), "
                "or drop --address to train on a local Ray") from None
    if ray.is_initialized():
        return ray
    if args.address is None:
        ray.init(num_cpus=args.num_cpus, include_dashboard=False, configure_logging=False, log_to_driver=False)
        return ray
    if use_cluster_token():
        from ray._raylet import Config  # as Ray's own _enable_token_auth: make this process see token mode

        Config.initialize("")
    try:
        ray.init(address=args.address, include_dashboard=False, log_to_driver=False)
    except (ConnectionError, RuntimeError) as err:
        raise RLlibError(f"cannot join the Ray cluster at {args.address}: {err}. A cluster with token authentication "
                         "(Ray's default) needs the head's token here: its ~/.ray/auth_token copied to this machine, "
                         "or RAY_AUTH_TOKEN set to it") from None
    return ray


REWARD_SCALE_KEY = "_reward_scale_gamma"  # in the env config: the discount of the reward scaling (absent: none)


class ReturnScaled(BaseParallelWrapper):
    """A PettingZoo parallel env whose rewards are divided by a running estimate of the standard
    deviation of the discounted return, as SB3's ``VecNormalize(norm_reward=True)`` does for
    ``train/ppo.py``: every step, each live agent's return ``R <- gamma R + r`` joins one running
    mean and variance (Chan et al.'s parallel update, SB3's ``RunningMeanStd``, shared by the
    agents as VecNormalize shares it by the sub-envs), the reward becomes ``r / sqrt(var + 1e-8)``
    clipped to +-10, and an agent's ``R`` restarts when its episode ends. Observations and infos
    are untouched (the safety counter reads the infos)."""

    def __init__(self, env, gamma: float, clip: float = 10.0):
        super().__init__(env)
        self.gamma, self.clip = float(gamma), float(clip)
        self.ret_mean, self.ret_var, self.ret_count = 0.0, 1.0, 1e-4
        self.returns: dict = {}

    def step(self, actions):
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        agents = list(rewards)
        ret = np.array([self.gamma * self.returns.get(a, 0.0) + rewards[a] for a in agents])
        if len(ret):
            batch_mean, batch_var, n = float(ret.mean()), float(ret.var()), len(ret)
            delta, total = batch_mean - self.ret_mean, self.ret_count + n
            self.ret_mean += delta * n / total
            self.ret_var = (self.ret_var * self.ret_count + batch_var * n
                            + delta ** 2 * self.ret_count * n / total) / total
            self.ret_count = total
        scale = math.sqrt(self.ret_var + 1e-8)
        scaled = {}
        for a, R in zip(agents, ret):
            scaled[a] = float(np.clip(rewards[a] / scale, -self.clip, self.clip))
            self.returns[a] = 0.0 if (terms.get(a, False) or truncs.get(a, False)) else float(R)
        return obs, scaled, terms, truncs, infos


def make_env(config: dict):
    """RLlib's env creator: the PettingZoo parallel env with ``config``'s kwargs (with
    ``REWARD_SCALE_KEY``: its rewards scaled, ``ReturnScaled``), wrapped by RLlib."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    from apf_envs import planar_arms_v0

    kwargs = dict(config)
    gamma = kwargs.pop(REWARD_SCALE_KEY, None)
    env = planar_arms_v0.parallel_env(**kwargs)
    return ParallelPettingZooEnv(env if gamma is None else ReturnScaled(env, gamma))


def policy_mapping(form: str):
    """The agent -> module id map: every arm to ``"shared"``, or each arm to its own id."""
    if form == "shared":
        return lambda agent_id, episode, **kwargs: SHARED_POLICY
    return lambda agent_id, episode, **kwargs: agent_id


def build_config(args: Args, agents: list[str]):
    """RLlib's ``PPOConfig`` of ``args`` (new API stack, torch)."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.tune.registry import register_env

    from agents.rllib import module_class

    register_env(ENV_NAME, make_env)
    model_config = {"fcnet_hiddens": list(args.hiddens), "fcnet_activation": args.activation,
                    "vf_share_layers": False, "free_log_std": True, "log_std_init": args.log_std_init,
                    "sb3_init": args.sb3_init}
    ids = [SHARED_POLICY] if args.policy == "shared" else list(agents)
    spec = MultiRLModuleSpec(rl_module_specs={m: RLModuleSpec(module_class=module_class(), model_config=model_config)
                                              for m in ids})
    return (PPOConfig()
            .api_stack(enable_rl_module_and_learner=True, enable_env_runner_and_connector_v2=True)
            .framework("torch")
            .environment(ENV_NAME, env_config={**args.env_kwargs(),
                                               **({REWARD_SCALE_KEY: args.gamma} if args.normalize_reward else {})})
            .multi_agent(policies=set(ids), policy_mapping_fn=policy_mapping(args.policy),
                         count_steps_by="env_steps")
            .rl_module(rl_module_spec=spec)
            .env_runners(num_env_runners=args.num_env_runners, num_envs_per_env_runner=args.num_envs_per_env_runner,
                         rollout_fragment_length="auto", sample_timeout_s=None)
            .learners(num_learners=args.num_learners, num_gpus_per_learner=args.num_gpus_per_learner)
            .training(train_batch_size_per_learner=args.train_batch_size // max(args.num_learners, 1),
                      minibatch_size=args.minibatch_size, num_epochs=args.num_epochs, lr=args.lr, gamma=args.gamma,
                      lambda_=args.lambda_, clip_param=args.clip_param, entropy_coeff=args.entropy_coeff,
                      vf_loss_coeff=args.vf_loss_coeff, vf_clip_param=math.inf, use_kl_loss=False,
                      grad_clip=args.grad_clip, grad_clip_by="global_norm")
            .callbacks(safety_callbacks_class())
            .debugging(seed=args.seed, log_level="ERROR"))


# -- the run directory ---------------------------------------------------------------------------------

def check_args(args: Args) -> None:
    """``ValueError`` naming the first option out of range."""
    for name in ("checkpoint_every", "total_timesteps", "train_batch_size", "minibatch_size", "num_epochs",
                 "num_envs_per_env_runner", "torch_threads"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("num_env_runners", "num_learners"):
        if getattr(args, name) < 0:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if args.minibatch_size > 2 * args.train_batch_size:
        raise ValueError(f"--minibatch-size ({args.minibatch_size}) must not exceed an iteration's agent steps")
    if args.num_cpus is not None and args.num_cpus < 1:
        raise ValueError(f"--num-cpus must be >= 1, got {args.num_cpus}")
    if args.address not in (None, "auto"):
        parse_address(args.address)


def record_of(args: Args, agents: list[str]) -> dict:
    """What ``args.json`` holds: what ``agents.RLlibAgent`` needs to load and feed the modules, and the
    arguments ``--resume`` continues with."""
    return {"algo": ALGO, "framework": "rllib", "form": args.policy, "agents": list(agents),
            "args": dataclasses.asdict(args), "env_kwargs": args.env_kwargs()}


def load_resume(args: Args) -> tuple[Args, Path, Path, dict]:
    """(saved args, run dir, last complete checkpoint, its counter state) of ``--resume``, or
    ``RLlibError`` saying what is missing; reads only (a failed resume leaves the directory as it is)."""
    run_dir = Path(args.resume)
    if not run_dir.is_dir():
        raise RLlibError(f"--resume {run_dir}: no such directory")
    record_path = run_dir / "args.json"
    try:
        record = json.loads(record_path.read_text())
        saved = {f.name: record["args"][f.name] for f in dataclasses.fields(Args) if f.name in record["args"]}
        saved["hiddens"] = tuple(saved["hiddens"])
        saved.setdefault("normalize_reward", False)  # a run from before the option trained on raw rewards
        resumed = dataclasses.replace(Args(**saved), resume=None, export=False, run_dir=str(run_dir),
                                      address=args.address, num_cpus=args.num_cpus,
                                      connect_timeout_s=args.connect_timeout_s)
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise RLlibError(f"--resume {run_dir}: {record_path} is missing or not a train/rllib.py args.json "
                         f"({type(err).__name__}: {err})") from None
    ckpt = last_complete(run_dir / "checkpoints")
    if ckpt is None:
        raise RLlibError(f"--resume {run_dir}: no complete checkpoint in {run_dir / 'checkpoints'} (one with "
                         f"{COMPLETE_MARK}); start a new run with another --run-dir instead")
    try:
        state = json.loads((ckpt / COMPLETE_MARK).read_text())
        state["iteration"], state["counts"]  # noqa: B018 - the keys a resume needs
    except (OSError, ValueError, KeyError) as err:
        raise RLlibError(f"--resume {run_dir}: {ckpt / COMPLETE_MARK} is corrupted ({type(err).__name__}: {err}); "
                         f"delete {ckpt} to resume from the checkpoint before it") from None
    return resumed, run_dir, ckpt, state


def restore(algo, ckpt: Path) -> None:
    """``algo.restore_from_path(ckpt)``, a corrupted checkpoint reported as ``RLlibError``."""
    try:
        algo.restore_from_path(str(Path(ckpt).resolve()))  # pyarrow reads a relative path as a URI with no scheme
    except Exception as err:  # RLlib raises many kinds (pickle, torch, FileNotFound) for a broken checkpoint
        raise RLlibError(f"--resume: checkpoint {ckpt} is corrupted or incomplete ({type(err).__name__}: {err}); "
                         f"delete it to resume from the checkpoint before it") from None


def save_checkpoint(algo, run_dir: Path, iteration: int, totals: SafetyCounter, wall_s: float) -> Path:
    """Write ``checkpoints/checkpoint_<iteration>`` (into a temporary name, renamed when complete), the
    counter totals last; keep the newest two complete ones."""
    ckpt_root = run_dir / "checkpoints"
    final = ckpt_root / f"checkpoint_{iteration:06d}"
    tmp = ckpt_root / f".tmp_{final.name}"
    shutil.rmtree(tmp, ignore_errors=True)
    algo.save_to_path(str(tmp.resolve()))
    (tmp / COMPLETE_MARK).write_text(json.dumps({"iteration": iteration, "counts": totals.counts(),
                                                 "wall_s": wall_s}) + "\n")
    shutil.rmtree(final, ignore_errors=True)
    tmp.rename(final)
    for old in complete_checkpoints(ckpt_root)[:-2]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def truncate_progress(path: Path, iteration: int) -> None:
    """Keep the rows of ``progress.csv`` up to ``iteration`` (the ones a resumed run does not redo)."""
    if not path.is_file():
        return
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["iteration"]) <= iteration]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=PROGRESS_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


def _get(d: dict, *keys, default=math.nan):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return default
        d = d[k]
    return d


def progress_row(result: dict, iteration: int, counts: dict, totals: SafetyCounter, wall_s: float, dt: float) -> dict:
    """One ``progress.csv`` row of one iteration's RLlib result and safety counts: ``env_steps`` and the
    ``total_*`` columns are the run's totals so far, the others this iteration's (``rllib_*_sampled``:
    what RLlib counted, a check on the counter's ``steps``)."""
    runners = result.get("env_runners", {})
    learners = result.get("learners", {})
    losses = {k: [v[k] for m, v in learners.items() if m != "__all_modules__" and isinstance(v, dict) and k in v]
              for k in ("policy_loss", "vf_loss", "entropy", "mean_kl_loss")}
    total = totals.summary()
    agent_steps = runners.get("num_agent_steps_sampled", math.nan)  # {agent: steps} in a multi-agent result
    return {"iteration": iteration, "env_steps": total["steps"], "wall_s": round(wall_s, 2),
            "env_steps_per_s": round(counts["steps"] / dt, 1) if dt > 0 else math.nan,
            "episode_return_mean": _get(runners, "episode_return_mean"),
            "episode_len_mean": _get(runners, "episode_len_mean"), "episodes": counts["episodes"],
            "success_rate": counts["successes"] / counts["episodes"] if counts["episodes"] else math.nan,
            "collisions": counts["collisions"], "overlaps": counts["overlaps"],
            "min_exact_clearance": counts["min_exact_clearance"],
            "shield_active_fraction": counts["shield_active"] / max(counts["steps"], 1),
            "total_collisions": total["collisions"], "total_overlaps": total["overlaps"],
            "total_min_exact_clearance": total["min_exact_clearance"],
            "rllib_env_steps_sampled": _get(runners, "num_env_steps_sampled"),
            "rllib_agent_steps_sampled": sum(agent_steps.values()) if isinstance(agent_steps, dict) else agent_steps,
            **{("mean_kl" if k == "mean_kl_loss" else k): (sum(v) / len(v) if v else math.nan)
               for k, v in losses.items()}}


def iteration_counts(result: dict) -> dict:
    """This iteration's safety counts from the result (``SafetyCounter.counts()`` keys; zeros where an env
    runner logged nothing)."""
    logged = _get(result, "env_runners", "safety", default={}) or {}
    counts = SafetyCounter().counts()
    for key in counts:
        if key in logged:
            value = logged[key]
            counts[key] = float(value) if key == "min_exact_clearance" else int(round(float(value)))
    return counts


def write_summary(run_dir: Path, totals: SafetyCounter, wall_s: float) -> dict:
    """``safety.json``: the counter's summary, the env steps trained and the wall time, as ``save_run``."""
    summary = {**totals.summary(), "total_timesteps": totals.steps, "wall_s": round(wall_s, 1)}
    (run_dir / "safety.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def export_modules(run_dir: Path, ckpt: Path) -> Path:
    """Copy the modules the learner saved into ``ckpt`` to ``run_dir/rl_module`` (what ``agents.RLlibAgent``
    loads)."""
    module_dir = run_dir / MODULE_DIR
    tmp = run_dir / f".tmp_{MODULE_DIR}"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(ckpt / "learner_group" / "learner" / "rl_module", tmp)
    shutil.rmtree(module_dir, ignore_errors=True)
    tmp.rename(module_dir)
    return module_dir


def export(args: Args) -> dict:
    """``--resume RUN_DIR --export``: ``safety.json`` (the totals at the last complete checkpoint, its wall
    time) and ``rl_module/`` (its modules), no training and no Ray; returns the summary."""
    _, run_dir, ckpt, state = load_resume(args)
    totals = SafetyCounter()
    totals.merge(state["counts"])
    export_modules(run_dir, ckpt)
    summary = write_summary(run_dir, totals, float(state.get("wall_s", 0.0)))
    print(f"[{ALGO}] exported {ckpt.name} of {run_dir} (iteration {state['iteration']}): {json.dumps(summary)}")
    return summary


def main(args: Args) -> dict:
    """Train (or resume), checkpointing; write ``args.json``, ``progress.csv``, ``safety.json``,
    ``rl_module/`` (the final modules) in the run dir; returns the safety summary."""
    check_args(args)
    if args.export:
        if args.resume is None:
            raise ValueError("--export needs --resume RUN_DIR (the run to export)")
        return export(args)
    require("ray.rllib", "rllib", "RLlib training")
    import torch

    state = None
    if args.resume is not None:
        args, run_dir, ckpt, state = load_resume(args)
    else:
        run_dir = args.resolved_run_dir()
        if (run_dir / "args.json").exists() or complete_checkpoints(run_dir / "checkpoints"):
            raise RLlibError(f"{run_dir} already holds a run (args.json or checkpoints): continue it with "
                             f"--resume {run_dir}, or pick another --run-dir")
    torch.set_num_threads(args.torch_threads)
    agents = list(make_env(args.env_kwargs()).possible_agents)
    init_ray(args)
    algo = build_config(args, agents).build_algo()
    try:
        totals, iteration, wall0 = SafetyCounter(), 0, 0.0
        if state is not None:
            restore(algo, ckpt)
            totals.merge(state["counts"])
            iteration, wall0 = int(state["iteration"]), float(state.get("wall_s", 0.0))
            truncate_progress(run_dir / "progress.csv", iteration)
            print(f"[{ALGO}] resumed {run_dir} from {ckpt.name}: iteration {iteration}, {totals.steps} env steps",
                  flush=True)
        else:
            run_dir.mkdir(parents=True, exist_ok=True)
            (run_dir / "args.json").write_text(json.dumps(record_of(args, agents), indent=2) + "\n")
        progress = run_dir / "progress.csv"
        new_file = not progress.is_file()
        start = time.perf_counter() - wall0
        with open(progress, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=PROGRESS_COLUMNS)
            if new_file:
                writer.writeheader()
            while totals.steps < args.total_timesteps:
                t0 = time.perf_counter()
                result = algo.train()
                dt = time.perf_counter() - t0
                iteration += 1
                counts = iteration_counts(result)
                if counts["steps"] == 0:
                    raise RLlibError("the env runners reported no safety counts (result['env_runners']['safety']); "
                                     "is SafetyCallbacks installed on every env runner?")
                totals.merge(counts)
                wall = time.perf_counter() - start
                row = progress_row(result, iteration, counts, totals, wall, dt)
                writer.writerow(row)
                f.flush()
                print(f"[{ALGO}] it {iteration} env steps {totals.steps}/{args.total_timesteps} "
                      f"({row['env_steps_per_s']:.0f}/s) return {row['episode_return_mean']:.4g} "
                      f"success {row['success_rate']:.3g} collisions {totals.collisions}", flush=True)
                if iteration % args.checkpoint_every == 0 or totals.steps >= args.total_timesteps:
                    save_checkpoint(algo, run_dir, iteration, totals, wall)
        wall = time.perf_counter() - start
        export_modules(run_dir, last_complete(run_dir / "checkpoints"))  # the final modules
        summary = write_summary(run_dir, totals, wall)
    finally:
        algo.stop()
    print(f"[{ALGO}] {run_dir}: {json.dumps(summary)}", flush=True)
    return summary


def cli(argv=None) -> dict:
    """The command line: ``main(tyro.cli(Args))``, a run that cannot start printed as one clear error."""
    args = tyro.cli(Args, args=argv)
    try:
        return main(args)
    except (RLlibError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    cli()
