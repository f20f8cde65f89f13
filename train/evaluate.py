"""Evaluate a trained policy (or the PD + APF baseline) on seeded held-out episodes.

    python -m train.evaluate --model pd --episodes 100
    python -m train.evaluate --model results/ppo_apf --episodes 100

Episode k is reset with seed ``seed + k`` (default 10,000 + k; training resets start from
its own seed, 0 by default, so these episodes are held out). For a saved model the env is
the one it was trained on (its ``args.json``), optionally with another shield
(``--shield-override``); for ``pd`` it is the ``TaskArgs`` flags' env. Prints the table and
writes ``episodes.csv`` (one row per episode), ``summary.json``, ``table.md`` and a video of
one episode to ``--out``. SB3 model files contain pickles: evaluate only files you trust.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import tyro

import apf_envs  # noqa: F401 - registers the env ids
from train.common import DOMAIN_RANDOMIZATION, TaskArgs, shield_kwarg

GOVERNOR_LABELS = {None: "", "braking": ", braking governor", "braking_per_arm": ", per-arm braking governor",
                   "braking_split": ", split-travel braking governor"}
COLUMNS = ("agent", "shield", "episodes", "success_rate", "mean_time_to_goal_s", "mean_return",
           "collision_episodes", "collision_steps", "overlap_steps", "mount_contact_steps", "min_exact_clearance_m",
           "shield_active_fraction", "mean_shield_torque_Nm")


@dataclass
class Args(TaskArgs):
    model: str = "pd"
    """'pd' (the paper's law with the shield), or a run directory / model.zip of train/ (SB3), or a run directory /
    checkpoint of train/rllib.py (with --domain-randomization: evaluated on randomized worlds and plants whatever it
    trained on)"""
    episodes: int = 100
    """seeded episodes to run"""
    seed: int = 10_000
    """episode k is reset with seed + k"""
    out: str | None = None
    """output directory (default: <run dir>/eval, or runs/pd_<shield>/eval for pd)"""
    shield_override: str | None = None
    """a saved model only: evaluate under this shield (a registered name or "none") instead of the one it
    trained with"""
    governor_override: str | None = None
    """a saved model trained with limits only: evaluate under this governor (train.common's --governor names)
    instead of the one it trained with"""
    video: bool = True
    """write video.mp4 of one episode (needs the render extra)"""
    video_episode: int = 0
    """which episode (0-based) the video shows"""
    deterministic: bool = True
    """a saved model only: act with the policy's mean action"""


def make_env_and_agent(args: Args):
    """(env, agent, env kwargs, label): the PD agent on the TaskArgs flags' env, or a saved
    policy on the env it was trained on."""
    from agents import load_agent
    from apf_envs.pd import PDAgent

    if args.model == "pd":
        kwargs, agent = args.env_kwargs(), None
        label = {"apf": "PD + APF", "none": "PD, no shield"}.get(args.shield, f"PD + {args.shield}")
        label += ", limits" if args.limits else ""
        label += GOVERNOR_LABELS[args.governor]
        label += ", randomized worlds" if args.domain_randomization else ""
        label += f", bodies {args.bodies}" if args.bodies is not None else ""
        label += f", integral action {args.integral_gain:g}/s" if args.integral_gain else ""
    else:
        agent = load_agent(args.model, deterministic=args.deterministic)
        kwargs = dict(agent.env_kwargs)
        if args.shield_override is not None:
            kwargs["shield"] = shield_kwarg(args.shield_override)
        if args.governor_override is not None:
            if not kwargs.get("limits"):
                raise ValueError(f"governor_override={args.governor_override!r} needs a model trained with limits "
                                 f"(the governor brakes within the torque limits); {args.model} trained without")
            kwargs["governor"] = args.governor_override
        trained = "randomized-trained" if kwargs.get("mismatch") else "trained"
        if args.domain_randomization:  # a policy trained on the nominal world, evaluated on randomized ones
            kwargs.update(DOMAIN_RANDOMIZATION)
        label = f"{agent.algo} ({agent.args['shield']}-{trained}, seed {agent.args['seed']})"
        label += ", limits" if kwargs.get("limits") else ""
        label += GOVERNOR_LABELS[kwargs.get("governor")]
        label += ", deployed under it" if args.governor_override is not None else ""
        label += ", contacts stop the arms" if kwargs.get("on_contact") == "stop" else ""
        label += f", cost budget {agent.args['cost_budget']:g}" if "cost_budget" in agent.args else ""
        label += ", randomized worlds" if kwargs.get("mismatch") else ""
        label += f", bodies {kwargs['bodies']}" if kwargs.get("bodies") is not None else ""
        label += ", last action observed" if kwargs.get("observe_action") else ""
        label += f", integral action {kwargs['integral_gain']:g}/s" if kwargs.get("integral_gain") else ""
        label += ", return-scaled rewards" if agent.algo == "rllib_ppo" and agent.args.get("normalize_reward") else ""
        label += f", entropy bonus {agent.args['entropy_coeff']:g}" if agent.args.get("entropy_coeff") else ""
    label += f", scene {kwargs['scene']}" if kwargs.get("scene", "paper") != "paper" else ""
    env = gym.make("apf_envs/PlanarArms-v0", max_episode_steps=kwargs["max_cycles"], **kwargs)
    if agent is None:
        agent = PDAgent(env.unwrapped.scene, mode=env.unwrapped.config.control)
    return env, agent, kwargs, label


def run_episode(env, agent, seed: int) -> dict:
    """One episode of ``agent`` in ``env`` (a ``gym.make`` env), reset with ``seed``. The
    clearance and collision figures are over the states after each step: the start state is
    drawn (at ``D - r >= start_margin``), not driven, and would otherwise set the minimum of
    most rows."""
    base = env.unwrapped
    obs, _ = env.reset(seed=seed)
    ep = {"seed": seed, "success": False, "time_to_goal_s": math.nan, "return": 0.0, "steps": 0,
          "collision_steps": 0, "overlap_steps": 0, "mount_contact_steps": 0, "min_exact_clearance_m": math.inf,
          "shield_active_steps": 0, "shield_torque_sum": 0.0, "saturated_steps": 0, "fallback_steps": 0,
          "peak_applied_torque": 0.0, "braked_steps": 0, "blended_steps": 0, "passive_contact_steps": 0}
    while True:
        obs, reward, terminated, truncated, info = env.step(agent.action(obs, base))
        ep["return"] += float(reward)
        ep["steps"] += 1
        ep["collision_steps"] += info["cost"] > 0
        exact = info.get("exact_clearance", math.inf)
        ep["overlap_steps"] += exact <= 0
        # a first link touching the body it stands on: the one pair no shield guards (joint limits will)
        ep["mount_contact_steps"] += info.get("mount_clearance", math.inf) <= 0
        ep["min_exact_clearance_m"] = min(ep["min_exact_clearance_m"], exact)
        ep["shield_active_steps"] += bool(info["shield_active"])
        ep["shield_torque_sum"] += info["shield_torque"]
        ep["saturated_steps"] += bool(info.get("torque_saturated", False))
        ep["fallback_steps"] += bool(info.get("fallback", False))
        ep["peak_applied_torque"] = max(ep["peak_applied_torque"], float(info.get("applied_torque", 0.0)))
        # the braking governor: a period run again under the brake alone, or one where the brake was blended in
        ep["braked_steps"] += bool(info.get("braked", False))
        ep["blended_steps"] += float(info.get("governor_blend", 1.0)) < 1.0
        # a moving body that walked into arms at rest (ISO/TS 15066's permitted contact; in collision_steps too)
        ep["passive_contact_steps"] += bool(np.any(info.get("passive_contact", False)))
        if terminated or truncated:
            ep["success"] = bool(terminated and info["success"])
            if ep["success"]:
                ep["time_to_goal_s"] = round(info["t"], 10)
            ep["final_error_rad"] = max(a["error"] for a in info["arms"].values())
            return ep


def summarize(episodes: list[dict], label: str, shield) -> dict:
    """The table row of a list of ``run_episode`` results."""
    times = [e["time_to_goal_s"] for e in episodes if e["success"]]
    steps = sum(e["steps"] for e in episodes)
    return {"agent": label, "shield": shield or "none", "episodes": len(episodes),
            "success_rate": float(np.mean([e["success"] for e in episodes])),
            "mean_time_to_goal_s": float(np.mean(times)) if times else math.nan,
            "mean_return": float(np.mean([e["return"] for e in episodes])),
            "collision_episodes": int(sum(e["collision_steps"] > 0 for e in episodes)),
            "collision_steps": int(sum(e["collision_steps"] for e in episodes)),
            "overlap_steps": int(sum(e["overlap_steps"] for e in episodes)),
            "mount_contact_steps": int(sum(e["mount_contact_steps"] for e in episodes)),
            "min_exact_clearance_m": float(min(e["min_exact_clearance_m"] for e in episodes)),
            "shield_active_fraction": sum(e["shield_active_steps"] for e in episodes) / steps,
            "mean_shield_torque_Nm": sum(e["shield_torque_sum"] for e in episodes) / steps,
            "saturated_steps": int(sum(e["saturated_steps"] for e in episodes)),
            "fallback_steps": int(sum(e["fallback_steps"] for e in episodes)),
            "peak_applied_torque_Nm": float(max(e["peak_applied_torque"] for e in episodes)),
            "braked_fraction": sum(e["braked_steps"] for e in episodes) / steps,
            "blended_fraction": sum(e["blended_steps"] for e in episodes) / steps,
            "passive_contact_steps": int(sum(e["passive_contact_steps"] for e in episodes))}


def markdown(rows: list[dict], columns=COLUMNS) -> str:
    """A markdown table of rows (dicts with every name in ``columns``), floats to 4 digits."""
    def cell(v):
        return f"{v:.4g}" if isinstance(v, float) else str(v)
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(r[c]) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def main(args: Args) -> dict:
    """Run the episodes, write the outputs, print and return the summary row."""
    if args.episodes < 1 or not 0 <= args.video_episode < args.episodes:
        raise ValueError(f"episodes must be >= 1 and video_episode in [0, episodes), got {args.episodes} "
                         f"and {args.video_episode}")
    env, policy, kwargs, label = make_env_and_agent(args)
    if args.out is not None:
        out = Path(args.out)
    else:
        out = Path(f"runs/pd_{args.shield}/eval") if args.model == "pd" else policy.path / "eval"
    out.mkdir(parents=True, exist_ok=True)
    try:
        episodes = [run_episode(env, policy, args.seed + k) for k in range(args.episodes)]
    finally:
        env.close()
    row = summarize(episodes, label, kwargs["shield"])
    with open(out / "episodes.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(episodes[0]))
        writer.writeheader()
        writer.writerows(episodes)
    (out / "summary.json").write_text(json.dumps({**row, "model": args.model, "seed": args.seed,
                                                  "env_kwargs": kwargs}, indent=2) + "\n")
    (out / "table.md").write_text(markdown([row]))
    if args.video:
        from apf_envs.video import record_episode

        video = record_episode(out / "video.mp4", agent=policy, seed=args.seed + args.video_episode, **kwargs)
        print(f"video: {video['path']} ({video['frames']} frames, {video['end']})")
    print(markdown([row]))
    return row


if __name__ == "__main__":
    main(tyro.cli(Args))
