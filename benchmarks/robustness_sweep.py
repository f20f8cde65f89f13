"""Robustness sweep (issue 14; a benchmark, not a test): how much disturbance, model mismatch,
noise and delay the shield survives, with and without the robust margin.

Run ``python benchmarks/robustness_sweep.py --json docs/data/robustness.json --figure
docs/robustness.png`` (the defaults: 10^5 env steps per policy per cell, about half an hour on 2
cores) or ``--steps 3000`` for a smoke run. Every cell is the native vector env on the crossing
task of the trained PPO (``results/ppo_apf``: base separation 2.5 m, ctrl_dt 0.05 s, 300
cycles), the APF shield (unlimited torque, as the paper's; ``--limits`` adds the preset's torque
and joint limits, ``--governor braking`` the braking governor), one option at one level, and
``shield_margin`` at each of ``--margins`` (default 0, plain, and 0.02 m, robust). Two policies
drive it, each for ``--steps`` env steps (episodes reset as the env does):

- ``pd``: the paper's PD law (a = 0: the joint target is the goal);
- ``ppo``: the shielded PPO of ``results/ppo_apf`` (deterministic; it reads the observations,
  so observation noise and delay reach it).

Per cell and policy the row has: env steps, episodes ended, success rate over ended episodes,
overlap steps (some pair of bodies that can meet at exact distance <= 0, mounts included),
guarded-pair overlaps (``clearance <= 0``), joint-limit crossings, torque-limit violations (a
joint's peak applied torque above its limit: impossible by construction, counted to show it),
steps with a saturated joint, unguarded steps, exceptions, the smallest exact clearance, and
the steps on which the certificate's premises held.
"""

from __future__ import annotations

import argparse
import json
import math
import time
import traceback

import gymnasium as gym
import numpy as np

import apf_envs  # noqa: F401  (registers the gym ids)
from apf_envs.robust import DISTURBANCE_KINDS

ENV = dict(task="crossing", control="impedance", base_separation=2.5, goal_spread=0.3, ctrl_dt=0.05,
           max_cycles=300, target_range=1.0, collision_penalty=200.0, shield="apf")


def levels(quick: bool = False, magnitudes=(3.0, 10.0, 30.0)) -> list[tuple[str, str, dict]]:
    """(option, level label, env kwargs) of every cell, the baseline first."""
    out = [("none", "-", {})]
    for kind in DISTURBANCE_KINDS:
        for mag in magnitudes:
            out.append((f"disturbance:{kind}", f"{mag:g} N m", dict(disturbance=dict(kind=kind, magnitude=mag))))
    for spread in (0.1, 0.25, 0.5):
        out.append(("mismatch", f"+-{spread:.0%}", dict(mismatch=dict(
            mass_scale=(1 - spread, 1 + spread), inertia_scale=(1 - spread, 1 + spread),
            com=(0.5 - spread / 2.5, 0.5 + spread / 2.5), viscous=(0.0, 4 * spread), coulomb=(0.0, 2 * spread)))))
    for std in (0.01, 0.05):
        out.append(("noise:observation", f"{std:g} rad, {5 * std:g} rad/s", dict(noise=dict(obs_q=std,
                                                                                          obs_dq=5 * std))))
    for std in (0.002, 0.01, 0.03):
        out.append(("noise:estimate", f"{std:g} rad", dict(noise=dict(est_q=std))))
    for k, unit in ((2, "step"), (1, "period"), (3, "period")):
        out.append(("delay", f"{k} {unit}{'s' if k > 1 else ''}", dict(action_delay=k, delay_unit=unit)))
    return out[:4] if quick else out


def run_cell(kwargs: dict, policy, steps: int, num_envs: int, seed: int) -> dict:
    env = gym.make_vec("apf_envs/PlanarArms-v0", num_envs=num_envs, vectorization_mode="vector_entry_point",
                       **{**ENV, **kwargs})
    task = env.unwrapped._task
    lim = task.scene.torque_limit_vector()
    row = dict(env_steps=0, episodes=0, successes=0, overlaps=0, guarded_overlaps=0, mount_contacts=0,
               joint_crossings=0, limit_violations=0, saturated=0, unguarded=0, premise_held=0, exceptions=0,
               min_exact_clearance=math.inf)
    obs, _ = env.reset(seed=seed)
    zero = np.zeros((num_envs,) + env.single_action_space.shape, np.float32)
    t0 = time.perf_counter()
    try:
        while row["env_steps"] < steps:
            action = zero if policy is None else policy.predict(obs, deterministic=True)[0]
            obs, _, term, trunc, info = env.step(action)
            row["env_steps"] += num_envs
            exact = info["exact_clearance"]
            row["overlaps"] += int(np.sum(exact <= 0))
            row["guarded_overlaps"] += int(np.sum(info["clearance"] <= 0))
            row["mount_contacts"] += int(np.sum(info["mount_clearance"] <= 0))
            if "joint_limit_clearance" in info:
                row["joint_crossings"] += int(np.sum(info["joint_limit_clearance"] <= 0))
            if "torque_saturated" in info:
                row["limit_violations"] += int(np.sum(np.any(task.sim.applied_torque > lim + 1e-9, axis=1)))
                row["saturated"] += int(np.sum(info["torque_saturated"]))
            row["unguarded"] += int(np.sum(info.get("unguarded", 0)))
            row["premise_held"] += int(np.sum(info["certificate_holds"]))
            row["min_exact_clearance"] = min(row["min_exact_clearance"], float(np.min(exact)))
            ended = term | trunc
            row["episodes"] += int(np.sum(ended))
            row["successes"] += int(np.sum(ended & info["success"]))
    except Exception:  # counted, never hidden: the row says how far it got
        row["exceptions"] += 1
        row["error"] = traceback.format_exc(limit=3)
    row["wall_s"] = round(time.perf_counter() - t0, 2)
    row["success_rate"] = row["successes"] / row["episodes"] if row["episodes"] else math.nan
    env.close()
    return row


def headline(rows: list[dict], key: str = "guarded_overlaps") -> list[dict]:
    """Per option and margin: the largest level (of a prefix in increasing order) with zero
    overlaps of the guarded pairs (``clearance <= 0``; exact geometry cannot overlap where the
    conservative clearance is positive) and no exception under both policies, and the first
    level that had some. A first link on its own pedestal (``mount_contacts``) is the pair no
    shield guards without joint limits: counted in the rows, not here. key="overlaps" counts
    every pair (with joint limits, which keep the first links off their mounts)."""
    out = {}
    for r in rows:
        if r["option"] == "none":
            continue
        cell = out.setdefault((r["option"], r["margin_m"]),
                              {"option": r["option"], "margin_m": r["margin_m"], "levels": {}})
        cell["levels"].setdefault(r["level"], 0)
        cell["levels"][r["level"]] += r[key] + r["exceptions"]
    result = []
    for cell in out.values():
        counts = list(cell["levels"].items())  # in increasing order
        first = next((i for i, (_, n) in enumerate(counts) if n), len(counts))
        result.append({"option": cell["option"], "margin_m": cell["margin_m"],
                       "largest_with_zero_overlaps": counts[first - 1][0] if first else "none",
                       "first_with_overlaps": counts[first][0] if first < len(counts) else "-"})
    return result


def markdown(rows: list[dict], key: str = "guarded_overlaps") -> tuple[str, str]:
    """(the headline table, the per-cell table) in markdown."""
    what = "guarded overlaps" if key == "guarded_overlaps" else "overlaps"
    head = [f"| option | largest level with 0 {what} (plain) | first level with some (plain) | "
            "largest (margin) | first (margin) |", "|---|---|---|---|---|"]
    lines = {}
    for h in headline(rows, key):
        lines.setdefault(h["option"], {})[h["margin_m"] > 0] = h
    for option, pair in lines.items():
        plain, robust = pair[False], pair.get(True, {"largest_with_zero_overlaps": "-", "first_with_overlaps": "-"})
        head.append(f"| {option} | {plain['largest_with_zero_overlaps']} | {plain['first_with_overlaps']} | "
                    f"{robust['largest_with_zero_overlaps']} | {robust['first_with_overlaps']} |")
    cells = ["| option | level | margin [m] | success PD / PPO | guarded overlap steps PD / PPO | mount contact "
             "steps PD / PPO | min exact clearance PD / PPO [m] | unguarded steps | exceptions |",
             "|---|---|---|---|---|---|---|---|---|"]
    index = {(r["option"], r["level"], r["margin_m"], r["policy"]): r for r in rows}
    for (option, level, margin, policy), r in index.items():
        if policy != "pd":
            continue
        ppo = index.get((option, level, margin, "ppo"))
        o = ppo or {k: math.nan for k in r}  # a PD-only sweep: PPO's columns nan, its counts 0 in the sums
        total = {k: r[k] + (ppo[k] if ppo else 0) for k in ("unguarded", "exceptions")}
        cells.append(f"| {option} | {level} | {margin:g} | {r['success_rate']:.2f} / {o['success_rate']:.2f} | "
                     f"{r['guarded_overlaps']} / {o['guarded_overlaps']} | {r['mount_contacts']} / "
                     f"{o['mount_contacts']} | {r['min_exact_clearance']:.3g} / {o['min_exact_clearance']:.3g} | "
                     f"{total['unguarded']} | {total['exceptions']} |")
    return "\n".join(head) + "\n", "\n".join(cells) + "\n"


def figure(rows: list[dict], path: str, limits: bool = False) -> None:
    """Per cell (one option at one level), per policy and margin: guarded-pair overlap steps, mount
    contact steps (fractions of the env steps) and the success rate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    combos = sorted({(r["policy"], r["margin_m"]) for r in rows})
    first = combos[0]
    cells = [(r["option"], r["level"]) for r in rows if (r["policy"], r["margin_m"]) == first]
    labels = [f"{o.split(':')[-1]} {lv}" for o, lv in cells]
    panels = (("guarded_overlaps", "guarded-pair overlap\nsteps / env steps"),
              ("mount_contacts", "mount contact\nsteps / env steps"), ("success_rate", "success rate"))
    fig, axes = plt.subplots(len(panels), 1, figsize=(14, 9), sharex=True)
    x = np.arange(len(cells))
    w = 0.8 / len(combos)
    for k, (policy, margin) in enumerate(combos):
        pick = {(r["option"], r["level"]): r for r in rows if (r["policy"], r["margin_m"]) == (policy, margin)}
        for ax, (key, _) in zip(axes, panels):
            v = [pick[c][key] if key == "success_rate" else pick[c][key] / max(pick[c]["env_steps"], 1)
                 for c in cells]
            ax.bar(x + (k - (len(combos) - 1) / 2) * w, v, w, label=f"{policy}, margin {margin:g} m")
    for ax, (_, ylabel) in zip(axes, panels):
        ax.set_ylabel(ylabel)
    axes[-1].set_xticks(x, labels, rotation=75, ha="right", fontsize=7)
    axes[0].legend(fontsize=8)
    torque = "torque and joint limits" if limits else "unlimited torque"
    axes[0].set_title(f"APF shield, crossing task, {torque}: one option per column, 10^5 env steps per bar")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=100_000, help="env steps per policy per cell")
    p.add_argument("--num-envs", type=int, default=250)
    p.add_argument("--margins", default="0,0.02", help="comma-separated shield_margin values [m] of each cell")
    p.add_argument("--options", default=None, help="comma-separated option prefixes to sweep (default all), e.g. "
                                                   "'disturbance'; the baseline always runs")
    p.add_argument("--policy", default="results/ppo_apf", help="the shielded PPO run ('' for PD only)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="the first cells only")
    p.add_argument("--magnitudes", default="3,10,30", help="the disturbance magnitudes [N m]")
    p.add_argument("--limits", action="store_true", help="the preset's torque and joint limits (limits=True)")
    p.add_argument("--governor", default=None, choices=["braking"], help="with --limits: the braking governor")
    p.add_argument("--json", default=None)
    p.add_argument("--figure", default=None)
    p.add_argument("--from-json", default=None, help="only print the tables (and --figure) of a saved --json")
    args = p.parse_args(argv)
    if args.from_json:
        with open(args.from_json) as f:
            saved = json.load(f)
        rows, key = saved["rows"], "overlaps" if saved["env"].get("limits") else "guarded_overlaps"
        for table in markdown(rows, key):
            print(table)
        saved["headline"] = headline(rows, key)  # recomputed: the saved one may be an older script's
        with open(args.from_json, "w") as f:
            json.dump(saved, f, indent=1)
        if args.figure:
            figure(rows, args.figure, bool(saved["env"].get("limits")))
        return rows
    ENV.update(limits=args.limits, governor=args.governor)
    policies = [("pd", None)]
    if args.policy:
        from agents.sb3 import SB3Agent

        policies.append(("ppo", SB3Agent(args.policy).model))
    rows = []
    print("| option | level | margin [m] | policy | env steps | success | overlaps | guarded overlaps | mount "
          "contacts | joint crossings | limit violations | saturated | unguarded | premise held | exceptions | "
          "min exact clearance [m] | env steps/s |")
    print("|" + "---|" * 17)
    chosen = levels(args.quick, tuple(float(m) for m in args.magnitudes.split(",")))
    if args.options:
        chosen = [c for c in chosen if c[0] == "none" or c[0].startswith(tuple(args.options.split(",")))]
    for option, level, kwargs in chosen:
        for margin in (float(m) for m in args.margins.split(",")):
            for name, policy in policies:
                row = run_cell({**kwargs, "shield_margin": margin}, policy, args.steps, args.num_envs, args.seed)
                row.update(option=option, level=level, margin_m=margin, policy=name)
                rows.append(row)
                print(f"| {option} | {level} | {margin:g} | {name} | {row['env_steps']} | {row['success_rate']:.3f} | "
                      f"{row['overlaps']} | {row['guarded_overlaps']} | {row['mount_contacts']} | "
                      f"{row['joint_crossings']} | {row['limit_violations']} | {row['saturated']} | "
                      f"{row['unguarded']} | {row['premise_held']} | {row['exceptions']} | "
                      f"{row['min_exact_clearance']:.4g} | {row['env_steps'] / row['wall_s']:.0f} |", flush=True)
    key = "overlaps" if args.limits else "guarded_overlaps"
    print()
    for table in markdown(rows, key):  # the same summary tables as --from-json
        print(table)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"env": ENV, "steps_per_policy": args.steps, "rows": rows, "headline": headline(rows, key)}, f,
                      indent=1)
    if args.figure:
        figure(rows, args.figure, args.limits)
    return rows


if __name__ == "__main__":
    main()
