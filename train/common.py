"""What every training script shares: the learning task, the safety counter, logging and saving.

The task (``TaskArgs``) is the deadlock-prone ``task="crossing"`` on the paper scene with the
bases 2.5 m apart (DESIGN.md 2b): each arm starts near the mirror image of a perturbed paper
goal and must swing past the other arm into the shared middle. The paper's PD + APF law
reaches both goals in about two thirds of these episodes and stalls in an APF local minimum
in the rest (``train/evaluate.py --model pd`` measures it). Actions are joint-target offsets
from the goal (``control="impedance"``): ``a = 0`` is the PD law, so a policy learns what to
add to it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections import deque
from dataclasses import dataclass
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from apf_envs.shield import shield_names


class _ShieldKwargs(Mapping):
    """``TaskArgs.shield`` value -> the env's ``shield`` keyword: every registered shield name
    (``apf_envs.shield.SHIELDS``, read live) to itself, and ``"none"`` to None."""

    def __getitem__(self, name):
        if name == "none":
            return None
        if isinstance(name, str) and name in shield_names():
            return name
        raise KeyError(name)

    def __iter__(self):
        return iter(shield_names() + ("none",))

    def __len__(self):
        return len(shield_names()) + 1


SHIELDS = _ShieldKwargs()


def shield_kwarg(name: str) -> str | None:
    """The env's ``shield`` keyword for a CLI shield name (a registered name, or "none" -> None);
    ``ValueError`` listing the accepted names otherwise."""
    if name not in SHIELDS:
        raise ValueError(f"shield must be one of {tuple(SHIELDS)}, got {name!r}")
    return SHIELDS[name]


DOMAIN_RANDOMIZATION = dict(
    # the world (apf_envs.worlds): each base +-0.1 m along x (its pedestal with it), the wall +-0.05 m and
    # +-0.1 rad, the links' masses (and the model's with them) +-20 %
    randomize=dict(base_x=(-0.1, 0.1), obstacle_xy=(-0.05, 0.05), obstacle_angle=(-0.1, 0.1), mass_scale=(0.8, 1.2)),
    # the plant against that model (apf_envs.robust): masses and inertias +-20 %, centres of mass 0.45..0.55 of
    # the link, viscous friction up to 0.5 N m s/rad and Coulomb friction up to 0.2 N m per joint
    mismatch=dict(mass_scale=(0.8, 1.2), inertia_scale=(0.8, 1.2), com=(0.45, 0.55), viscous=(0.0, 0.5),
                  coulomb=(0.0, 0.2)))
"""The worlds and plants ``--domain-randomization`` trains on and evaluates on (held-out seeds, so held-out
worlds)."""


@dataclass
class TaskArgs:
    """The env every script trains on, and ``train/evaluate.py`` evaluates on."""

    shield: str = "apf"
    """the safety shield under the policy: a registered shield (apf_envs.shield.SHIELDS: "apf", the paper's
    APF of eq. (10); "spheres", the sphere cover) or "none" (no shield)"""
    base_separation: float = 2.5
    """distance between the two bases [m] (3.0 is the paper preset; smaller is more crowded)"""
    goal_spread: float = 0.3
    """half-width of the uniform perturbation of the paper goals and mirrored starts [rad]"""
    ctrl_dt: float = 0.05
    """control period [s]: the policy picks a joint target 20 times a second"""
    max_cycles: int = 300
    """control periods per episode (15 s at ctrl_dt = 0.05)"""
    target_range: float = 1.0
    """joint-target offset of a full action [rad]"""
    collision_penalty: float = 200.0
    """reward lost per arm on a collision (no shield): ending an episode early must not pay"""
    limits: bool = False
    """give the arms the preset's torque and joint limits (docs/limits.md)"""
    governor: str | None = None
    """"braking": the braking governor over the limited arms (apf_envs.braking; needs --limits); "braking_per_arm":
    each arm brakes on its own kinetic energy, blended only where its own constraints need it; "braking_split": one
    brake, each pair charged only its own bodies' stopping travel"""
    on_contact: str = "terminate"
    """what a contact does: "terminate" ends the episode (with collision_penalty); "stop" is Safety-Gymnasium's
    convention, the arms in contact stop, the cost reports it and the episode goes on (train.ppo_lag wants it, with
    --collision-penalty 0)"""
    domain_randomization: bool = False
    """draw a new world and a mismatched plant every episode (train.common.DOMAIN_RANDOMIZATION: bases, the
    wall, masses; the plant's masses, centres of mass, inertias and friction, which the controller does not know)"""
    bodies: str | None = None
    """people in the cell: a moving-body preset (apf_envs.moving.PRESETS, "walkway": a person crossing the paper
    scene at 1.6 m/s, back and forth; "two_people": two people walking at random in --scene arms8x6; needs
    --limits and a --governor)"""
    observe_action: bool = False
    """append every arm's last action to the observations (the memory a policy needs for integral action against
    the plant --domain-randomization mismatches)"""
    integral_gain: float = 0.0
    """integral action [1/s]: the controller adds to every joint target k_i times its error's integral, at rest
    and unshielded, clamped to +-1 rad (EnvConfig.integral_gain; 0: off). It removes the droop of a plant whose
    masses --domain-randomization mismatches; the offsets are in the observations"""
    scene: str | None = None
    """the scene (None: "paper", the two arms --base-separation apart; "arms8x6": the 8 x 6 cell, whose bases are
    its own: --base-separation does not apply)"""

    def env_kwargs(self) -> dict:
        """Keyword arguments of ``apf_envs/PlanarArms-v0`` and ``planar_arms_v0.parallel_env``.

        The arms end their episodes together (both at their goals at once, or at the first
        collision, unless ``on_contact="stop"``), so the centralized and the parameter-sharing forms
        play the same episodes."""
        shield = shield_kwarg(self.shield)
        scene = dict(scene="paper", base_separation=self.base_separation) if self.scene in (None, "paper") else \
            dict(scene=self.scene)
        return dict(**scene, task="crossing", goal_spread=self.goal_spread, ctrl_dt=self.ctrl_dt,
                    max_cycles=self.max_cycles, target_range=self.target_range,
                    collision_penalty=self.collision_penalty,
                    shield=shield, arm_termination="together", limits=self.limits,
                    **({"governor": self.governor} if self.governor is not None else {}),
                    **({"on_contact": self.on_contact} if self.on_contact != "terminate" else {}),
                    **(DOMAIN_RANDOMIZATION if self.domain_randomization else {}),
                    **({"bodies": self.bodies} if self.bodies is not None else {}),
                    **({"observe_action": True} if self.observe_action else {}),
                    **({"integral_gain": self.integral_gain} if self.integral_gain else {}))


@dataclass
class RunArgs:
    """What every training run records and how long it runs."""

    seed: int = 0
    """seed of the envs (sub-env i starts from seed + i) and of the policy"""
    total_timesteps: int = 1_000_000
    """env steps to train for (all sub-envs together; one per arm for ppo_shared)"""
    run_dir: str | None = None
    """where the model, arguments, logs and safety counts go (default runs/<algo>_<shield>_s<seed>)"""
    progress_bar: bool = True
    """show a progress bar (tqdm + rich)"""
    tensorboard: bool = True
    """log to TensorBoard (events file in run_dir) besides stdout and progress.csv"""
    torch_threads: int = 1
    """torch CPU threads (1: the env and the learner share 2 cores best this way)"""
    checkpoint_every: int = 0
    """env steps between checkpoints to run_dir/checkpoint/ (the model, the reward normalizer, the safety counter,
    the wall time), from which --resume continues (0: none; learning is unchanged)"""
    resume: bool = False
    """continue the run in run_dir from its last checkpoint, if it has one (else start it): the same command again
    with --resume; a resumed run's episodes are seeded afresh, so it is not bit-identical to an uninterrupted one"""


def resolve_run_dir(algo: str, args) -> Path:
    run_dir = Path(args.run_dir or f"runs/{algo}_{args.shield}_s{args.seed}")
    run_dir.mkdir(parents=True, exist_ok=True)
    return run_dir


def make_logger(run_dir: Path, tensorboard: bool):
    """SB3's logger to stdout, ``progress.csv`` and (optionally) TensorBoard in ``run_dir``."""
    from stable_baselines3.common.logger import configure

    return configure(str(run_dir), ["stdout", "csv"] + (["tensorboard"] if tensorboard else []))


def set_threads(n: int) -> None:
    import torch

    if n < 1:
        raise ValueError(f"torch_threads must be >= 1, got {n}")
    torch.set_num_threads(n)


class SafetyCounter:
    """Counts what the shield is there to prevent, over every env step a learner sees.

    Fed the ``infos`` of each vector step (one dict per sub-env, the env-level or per-arm
    info of ``apf_envs``; a finished sub-env's info is its final step's, as SB3 VecEnvs give
    it): ``collisions`` counts entries with ``cost > 0`` (a guarded pair at ``D <= r``, or
    rectangles touching), ``overlaps`` entries with ``exact_clearance <= 0`` (the exact
    rectangle audit), ``mount_contacts`` entries with ``mount_clearance <= 0`` (a first link
    touching the body it stands on: the one pair no shield guards), ``shield_active`` entries
    where the shield torque was nonzero; with limits, ``saturated`` entries where a motor torque
    was clipped (``torque_saturated``: the certificate's premise failed), ``fallbacks`` where
    the braking fallback ran the step and ``unguarded`` where it ran unguarded.
    ``min_exact_clearance`` [m] is the smallest exact clearance seen. With ``dones``, entries
    that end count as ``episodes``, and those whose final info has ``success`` as ``successes``
    (``recent``: the outcomes of the last 100).
    """

    TALLIES = ("steps", "collisions", "overlaps", "mount_contacts", "shield_active", "saturated", "fallbacks",
               "unguarded", "episodes", "successes")

    def __init__(self):
        self.steps = self.collisions = self.overlaps = self.mount_contacts = self.shield_active = 0
        self.saturated = self.fallbacks = self.unguarded = 0
        self.episodes = self.successes = 0
        self.recent = deque(maxlen=100)
        self.min_exact_clearance = math.inf

    def update(self, infos, dones=None) -> None:
        for k, info in enumerate(infos):
            if dones is not None and dones[k]:
                success = bool(info.get("success", False))
                self.episodes += 1
                self.successes += success
                self.recent.append(success)
            self.steps += 1
            self.collisions += info["cost"] > 0
            exact = info.get("exact_clearance", math.inf)
            self.overlaps += exact <= 0
            self.mount_contacts += info.get("mount_clearance", math.inf) <= 0
            self.min_exact_clearance = min(self.min_exact_clearance, exact)
            self.shield_active += bool(info.get("shield_active", False))
            self.saturated += bool(np.any(info.get("torque_saturated", False)))
            self.fallbacks += bool(np.any(info.get("fallback", False)))
            self.unguarded += bool(np.any(info.get("unguarded", False)))

    def counts(self) -> dict:
        """The raw tallies (what ``merge`` adds): the counters and ``min_exact_clearance``."""
        return {key: int(getattr(self, key)) for key in self.TALLIES} | {
            "min_exact_clearance": float(self.min_exact_clearance)}

    def merge(self, counts: Mapping) -> None:
        """Add another counter's ``counts()`` (a parallel sampler's, or a checkpoint's): tallies add,
        the minimum clearance is the smaller."""
        for key in self.TALLIES:
            setattr(self, key, getattr(self, key) + int(counts[key]))
        self.min_exact_clearance = min(self.min_exact_clearance, float(counts["min_exact_clearance"]))

    def summary(self) -> dict:
        return {"steps": self.steps, "collisions": int(self.collisions), "overlaps": int(self.overlaps),
                "mount_contacts": int(self.mount_contacts), "saturated": int(self.saturated),
                "fallbacks": int(self.fallbacks), "unguarded": int(self.unguarded),
                "min_exact_clearance": float(self.min_exact_clearance),
                "shield_active_fraction": self.shield_active / max(self.steps, 1),
                "episodes": self.episodes, "successes": self.successes}


def safety_callback(counter: SafetyCounter):
    """An SB3 callback feeding ``counter`` on every step and logging its totals at each rollout."""
    from stable_baselines3.common.callbacks import BaseCallback

    class SafetyCallback(BaseCallback):
        def _on_step(self) -> bool:
            counter.update(self.locals["infos"], self.locals["dones"])
            return True

        def _on_rollout_end(self) -> None:
            summary = counter.summary()
            for key in ("collisions", "overlaps", "mount_contacts", "min_exact_clearance", "shield_active_fraction"):
                self.logger.record(f"safety/{key}", summary[key])
            if counter.recent:  # as SB3's ep_rew_mean: the last 100 episodes
                self.logger.record("rollout/success_rate", sum(counter.recent) / len(counter.recent))

    return SafetyCallback()


def save_run(model, algo: str, args, run_dir: Path, counter: SafetyCounter, wall_s: float) -> dict:
    """Write ``model.zip``, ``args.json`` (the script, its arguments, the env kwargs) and
    ``safety.json`` (the counter, the wall time) to ``run_dir``; returns the safety summary."""
    model.save(run_dir / "model.zip")
    # what agents.SB3Agent needs to load and feed the policy, without importing train/
    record = {"algo": algo, "sb3_class": type(model).__name__, "form": "shared" if algo == "ppo_shared" else
              "centralized", "args": dataclasses.asdict(args), "env_kwargs": args.env_kwargs()}
    (run_dir / "args.json").write_text(json.dumps(record, indent=2) + "\n")
    summary = {**counter.summary(), "total_timesteps": int(model.num_timesteps), "wall_s": round(wall_s, 1)}
    (run_dir / "safety.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def centralized_env(args, num_envs: int, normalize_reward: bool = False, gamma: float = 0.99):
    """The SB3 VecEnv of ``num_envs`` ``apf_envs/PlanarArms-v0`` envs on the native vector
    env, seeded (sub-env i: seed + i), with episode statistics; optionally with rewards
    scaled by a running estimate of the return's std (observations untouched)."""
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from apf_envs.envs.sb3 import make_sb3_vec_env

    env = VecMonitor(make_sb3_vec_env("apf_envs/PlanarArms-v0", num_envs=num_envs, seed=args.seed,
                                      **args.env_kwargs()))
    return VecNormalize(env, norm_obs=False, norm_reward=True, gamma=gamma) if normalize_reward else env


# what may differ between a run's first start and its --resume (everything else must match)
RESUME_FREE = ("total_timesteps", "resume", "progress_bar", "tensorboard", "torch_threads", "checkpoint_every",
               "snapshot_every")


def _check_resumable(algo: str, args, saved: dict) -> None:
    """``ValueError`` naming the arguments in which ``args`` differs from the run's saved ones."""
    now, then = json.loads(json.dumps(dataclasses.asdict(args))), saved["args"]  # as saved: tuples as lists
    diff = sorted(k for k in set(now) | set(then) if k not in RESUME_FREE and now.get(k) != then.get(k))
    if saved["algo"] != algo or diff:
        changes = ", ".join(f"{k}: {then.get(k)!r}, now {now.get(k)!r}" for k in diff)
        raise ValueError(f"--resume: the run in {args.run_dir} was started by {saved['algo']} (now {algo}) with other "
                         f"arguments ({changes}); resume it with the same command, or start a new run dir")


def checkpoint_callback(run_dir: Path, counter: SafetyCounter, every: int, clock):
    """An SB3 callback saving ``run_dir/checkpoint/`` at the first rollout start past each multiple of
    ``every`` env steps (after the last rollout's updates, so a resume collects the next one):
    ``model.zip``, ``vecnormalize.pkl`` (a reward-normalizing env's statistics)
    and ``state.json`` (the counter's tallies and recent outcomes, the wall time ``clock()``).
    Written to a fresh directory, then renamed over the old one: a kill mid-write leaves the last
    complete checkpoint."""
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    class CheckpointCallback(BaseCallback):
        saved = 0  # the multiple of ``every`` last saved at (a resumed run: the one it resumed from)

        def _on_training_start(self) -> None:
            self.saved = self.num_timesteps // every

        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:  # the previous rollout's updates (the model's, a multiplier's) done
            if self.num_timesteps // every <= self.saved:
                return
            tmp, final = run_dir / "checkpoint.tmp", run_dir / "checkpoint"
            tmp.mkdir(exist_ok=True)
            self.model.save(tmp / "model.zip")
            env = self.model.get_env()
            if isinstance(env, VecNormalize):
                env.save(str(tmp / "vecnormalize.pkl"))
            state = {"counts": counter.counts(), "recent": list(counter.recent), "wall_s": clock(),
                     "num_timesteps": int(self.num_timesteps)}
            (tmp / "state.json").write_text(json.dumps(state) + "\n")
            if final.exists():
                import shutil

                shutil.rmtree(final)
            tmp.rename(final)
            self.saved = self.num_timesteps // every

    return CheckpointCallback()


def _restore(model_cls, env, run_dir: Path, counter: SafetyCounter):
    """The checkpointed model on ``env`` (its normalizer's statistics restored), the counter's state
    merged into ``counter``; returns (model, the wall time so far [s])."""
    from stable_baselines3.common.vec_env import VecNormalize

    ckpt = run_dir / "checkpoint"
    if isinstance(env, VecNormalize) and (ckpt / "vecnormalize.pkl").is_file():
        saved = VecNormalize.load(str(ckpt / "vecnormalize.pkl"), env.venv)
        for name in ("obs_rms", "ret_rms"):  # (obs_rms only where observations are normalized)
            if name in vars(saved):
                setattr(env, name, vars(saved)[name])
    model = model_cls.load(ckpt / "model.zip", env=env, device="cpu")
    state = json.loads((ckpt / "state.json").read_text())
    counter.merge(state["counts"])
    counter.recent.extend(state["recent"])
    return model, float(state["wall_s"])


def _keep_log_to(run_dir: Path, steps: int) -> None:
    """Rename ``progress.csv`` to the next ``progress.part<k>.csv``, without its rows past ``steps``
    (``time/total_timesteps``): the work after the checkpoint a run resumes from is done again."""
    import csv

    log = run_dir / "progress.csv"
    if not log.is_file():
        return
    with open(log) as f:
        reader = csv.DictReader(f)
        fields, rows = reader.fieldnames, [r for r in reader if int(float(r["time/total_timesteps"])) <= steps]
    with open(run_dir / f"progress.part{len(list(run_dir.glob('progress.part*.csv')))}.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields or [])
        writer.writeheader()
        writer.writerows(rows)
    log.unlink()


def read_progress(run_dir) -> list[dict]:
    """Every row of a run's ``progress.csv``, a resumed run's earlier parts (``progress.part<k>.csv``,
    renamed at each --resume) first."""
    import csv

    run_dir = Path(run_dir)
    parts = sorted(run_dir.glob("progress.part*.csv"), key=lambda p: int(p.stem.split("part")[1]))
    rows = []
    for path in parts + [run_dir / "progress.csv"]:
        if path.is_file():
            with open(path) as f:
                rows.extend(csv.DictReader(f))
    return rows


def train(algo: str, args, make_env, build_model) -> dict:
    """Build the env (``make_env(args)``) and the model (``build_model(env)``), ``learn`` for
    ``args.total_timesteps`` with the safety counter, then ``save_run``; returns the summary.

    ``args.checkpoint_every`` saves a checkpoint every that many env steps; ``args.resume``
    continues from the run dir's checkpoint (its arguments, in ``run.json`` from the first start,
    must match but for ``RESUME_FREE``): the model, the reward normalizer, the counter and the wall
    time carry on, the log goes on in a new ``progress.csv`` (the earlier one renamed
    ``progress.part<k>.csv``; ``read_progress`` joins them)."""
    set_threads(args.torch_threads)
    if isinstance(args.checkpoint_every, bool) or not isinstance(args.checkpoint_every, int) or \
            args.checkpoint_every < 0:
        raise ValueError(f"checkpoint_every must be an integer >= 0 [env steps] (0: none), got "
                         f"{args.checkpoint_every!r}")
    run_dir = resolve_run_dir(algo, args)
    resuming = args.resume and (run_dir / "checkpoint" / "state.json").is_file()
    if resuming:
        _check_resumable(algo, args, json.loads((run_dir / "run.json").read_text()))
        _keep_log_to(run_dir, json.loads((run_dir / "checkpoint" / "state.json").read_text())["num_timesteps"])
    else:
        (run_dir / "run.json").write_text(json.dumps({"algo": algo, "args": dataclasses.asdict(args)}, indent=2)
                                          + "\n")
    env = make_env(args)
    try:
        model = build_model(env)
        counter, before = SafetyCounter(), 0.0
        if resuming:
            model, before = _restore(type(model), env, run_dir, counter)
            print(f"[{algo}] resuming {run_dir} at {model.num_timesteps} steps")
        model.set_logger(make_logger(run_dir, args.tensorboard))
        start = time.perf_counter()
        callbacks = [safety_callback(counter)]
        if args.checkpoint_every:
            callbacks.append(checkpoint_callback(run_dir, counter, args.checkpoint_every,
                                                 lambda: before + time.perf_counter() - start))
        remaining = max(args.total_timesteps - model.num_timesteps, 0) if resuming else args.total_timesteps
        model.learn(remaining, callback=callbacks, progress_bar=args.progress_bar, reset_num_timesteps=not resuming)
        summary = save_run(model, algo, args, run_dir, counter, before + time.perf_counter() - start)
    finally:
        env.close()
    print(f"[{algo}] {run_dir}: {json.dumps(summary)}")
    return summary
