"""Stress of the torque- and joint-limited envs (issue 12; a benchmark, not a test).

Run ``python benchmarks/limits_stress.py`` (the defaults: 10^6 env steps per case; under full
push the limited APF runs at a few hundred env steps per second on 2 cores, so budget hours)
or ``--steps 20000`` for a smoke run. Every case is the native vector env
(``gym.make_vec(..., vectorization_mode="vector_entry_point")``, ``limits=True``) on the paper
preset's scene with one task (``random``, ``crossing``), one control mode (``torque`` at
``tau_max`` [N m], ``impedance`` at its full target range) and one shield (``apf``,
``spheres``, ``cbf``, the CBF-QP filter, torque mode only, and ``none``), driven in blocks of
200 steps cycling through three action kinds: uniform in the action box, bang-bang (each
entry -1 or +1 at random every step) and a constant push (one random corner of the box per
env, held for the block). Episodes end and reset as the env does (autoreset).

With ``--governor braking`` every case runs under the braking governor and the row adds its braked
steps (run again under the brake alone), blended steps (the brake mixed in: ``governor_blend`` < 1),
premise failures (``certificate_holds`` False) and smallest braking margins.

Per case it prints one markdown row: env steps; overlaps (env steps where any pair of bodies
that can meet has an exact distance <= 0: ``exact_clearance <= 0`` of some arm, which
includes the first links against their mounts), of them mount contacts (``mount_clearance
<= 0``: a first link on what it stands on, the pair no shield guards without joint limits)
and other overlaps (the env's deepest overlap is not its mount contact); joint-limit crossings
(``joint_limit_clearance <= 0``); limit violations (an integrator evaluation whose applied
torque exceeds that joint's limit, from each joint's peak over the period's accepted
integrator evaluations, ``VecSimulator.applied_torque``: impossible by construction, counted
to show it); env steps with a saturated joint (``torque_saturated``, the certificate's premise
failed); fallbacks and unguarded fallbacks (``info["fallback"]``, ``info["unguarded"]``);
exceptions; the peak applied torque; env steps per second and accepted integrator steps per
second; for ``cbf``, the filter's slack and fallback steps. ``--json PATH`` also writes the rows.
"""

from __future__ import annotations

import argparse
import json
import time
import traceback

import gymnasium as gym
import numpy as np

import apf_envs  # noqa: F401  (registers the gym ids)

KINDS = ("uniform", "bang-bang", "push")
BLOCK = 200


def run_case(task: str, control: str, shield: str, steps: int, num_envs: int, tau_max: float, seed: int,
             limits: bool = True, governor: str | None = None) -> dict:
    kwargs = dict(task=task, control=control, shield=None if shield == "none" else shield, limits=limits,
                  governor=governor)
    if control == "torque":
        kwargs["tau_max"] = tau_max
    env = gym.make_vec("apf_envs/PlanarArms-v0", num_envs=num_envs, vectorization_mode="vector_entry_point",
                       **kwargs)
    lim = env.unwrapped.scene.torque_limit_vector()
    limited = bool(np.isfinite(lim).any())
    rng = np.random.default_rng(seed)
    shape = (num_envs,) + env.single_action_space.shape
    row = dict(task=task, control=control, shield=shield, env_steps=0, overlaps=0, mount_contacts=0,
               other_overlaps=0, joint_crossings=0,
               limit_violations=0, saturated=0, fallbacks=0, unguarded=0, exceptions=0, peak_applied=0.0,
               evaluations=0, seconds=0.0, braked=0, blended=0, premise_failures=0, min_braking_margin=float("inf"),
               min_joint_braking_margin=float("inf"))
    env.reset(seed=seed)
    push = np.zeros(shape)
    t0 = time.perf_counter()
    for k in range(max(1, steps // num_envs)):
        kind = KINDS[(k // BLOCK) % len(KINDS)]
        if kind == "uniform":
            a = rng.uniform(-1.0, 1.0, shape)
        elif kind == "bang-bang":
            a = rng.choice([-1.0, 1.0], size=shape)
        else:
            if k % BLOCK == 0:
                push = rng.choice([-1.0, 1.0], size=shape)
            a = push
        try:
            _, _, _, _, info = env.step(a.astype(np.float32))
        except Exception:  # counted, never expected: the env must not raise on an admissible action
            row["exceptions"] += 1
            traceback.print_exc()
            env.reset(seed=seed + k)
            continue
        row["env_steps"] += num_envs
        if "exact_clearance" in info:
            exact, mount = info["exact_clearance"], info["mount_clearance"]
            row["overlaps"] += int(np.count_nonzero(exact <= 0))
            row["mount_contacts"] += int(np.count_nonzero(mount <= 0))
            # the deepest overlap of the env is not a first link on its mount (the env-level info holds the
            # smallest of each over the arms, so an overlap shallower than a mount contact is not seen here)
            row["other_overlaps"] += int(np.count_nonzero((exact <= 0) & (mount > exact)))
        row["fallbacks"] += int(np.count_nonzero(info["fallback"]))
        if limited:
            row["joint_crossings"] += int(np.count_nonzero(info["joint_limit_clearance"] <= 0))
            row["saturated"] += int(np.count_nonzero(info["torque_saturated"]))
            row["unguarded"] += int(np.count_nonzero(info["unguarded"]))
        row["evaluations"] += int(np.sum(info["integrator_steps"]))
        if governor is not None:
            row["braked"] += int(np.count_nonzero(info["braked"]))
            row["blended"] += int(np.count_nonzero(info["governor_blend"] < 1.0))
            row["premise_failures"] += int(np.count_nonzero(~info["certificate_holds"]))
            row["min_braking_margin"] = min(row["min_braking_margin"], float(np.min(info["braking_margin"])))
            row["min_joint_braking_margin"] = min(row["min_joint_braking_margin"],
                                                  float(np.min(info["joint_braking_margin"])))
        if "filter_status" in info:
            row["filter_slack"] = row.get("filter_slack", 0) + int(np.count_nonzero(info["filter_status"] == 1))
            row["filter_fallback"] = row.get("filter_fallback", 0) + int(np.count_nonzero(info["filter_status"] >= 2))
        if limited:
            applied = env.unwrapped._task.sim.applied_torque  # (N, nq) each joint's peak over the period
            row["limit_violations"] += int(np.count_nonzero(applied > lim * (1 + 1e-12)))
            row["peak_applied"] = max(row["peak_applied"], float(np.max(info["applied_torque"])))
    row["seconds"] = time.perf_counter() - t0
    env.close()
    return row


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=1_000_000, help="env steps per case")
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--tau-max", type=float, default=200.0, help="torque mode's policy torque scale [N m]")
    p.add_argument("--tasks", default="random,crossing")
    p.add_argument("--controls", default="torque,impedance")
    p.add_argument("--shields", default="apf,spheres,cbf,none")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-limits", action="store_true", help="the unlimited arm (the default env): fallbacks and "
                   "exceptions only")
    p.add_argument("--governor", default=None, choices=["braking"], help="EnvConfig.governor (apf_envs.braking): "
                   "adds braked steps, premise failures and the smallest braking margins")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    rows = []
    print("| task | control | shield | env steps | overlaps | mount contacts | other overlaps | joint crossings | "
          "limit violations | saturated | "
          "fallbacks | unguarded | exceptions | peak applied [N m] | env steps/s | integrator steps/s | "
          "filter slack / fallback |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for task in args.tasks.split(","):
        for control in args.controls.split(","):
            for shield in args.shields.split(","):
                if shield == "cbf" and control != "torque":
                    continue  # a torque filter: the impedance law runs at the integrator rate
                r = run_case(task, control, shield, args.steps, args.num_envs, args.tau_max, args.seed,
                             limits=not args.no_limits, governor=args.governor)
                rows.append(r)
                print(f"| {task} | {control} | {shield} | {r['env_steps']:,} | {r['overlaps']:,} | "
                      f"{r['mount_contacts']:,} | {r['other_overlaps']:,} | "
                      f"{r['joint_crossings']:,} | {r['limit_violations']} | {r['saturated']:,} | {r['fallbacks']:,} | "
                      f"{r['unguarded']:,} | {r['exceptions']} | {r['peak_applied']:.1f} | "
                      f"{r['env_steps'] / r['seconds']:,.0f} | {r['evaluations'] / r['seconds']:,.0f} | "
                      f"{r.get('filter_slack', '-')} / {r.get('filter_fallback', '-')} |"
                      + (f" braked {r['braked']:,}, blended {r['blended']:,}, premise failures "
                         f"{r['premise_failures']}, min margins "
                         f"{r['min_braking_margin']:.4f} m / {r['min_joint_braking_margin']:.4f} rad"
                         if args.governor else ""), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(args=vars(args), rows=rows), f, indent=1)
    return rows


if __name__ == "__main__":
    main()
