"""The certificate audit (issue 23; a benchmark, not a test): does ``info["certificate"]`` ever
say "certified" where some pair of bodies is in contact?

Every cell is one configuration driven by one adversarial policy in the native vector env,
``--steps`` env steps. Configurations (``CONFIGS``): ``apf`` (the default shield, unlimited torque,
torque mode at ``tau_max`` = 200 N m), ``apf+limits+governor`` (torque and joint limits, the
braking governor; ``apf+limits+split``: its split-travel form), ``cbf+limits`` (the CBF-QP filter
under the limits), ``randomized`` (apf in randomized worlds), ``disturbance`` (apf with a 5 N m step
disturbance within its declared bound), ``arms8x6`` (the 8 x 6 scene, crossing task),
``governor+disturbance`` (the governor under a 0.3 N m step disturbance, within the 0.359 N m its
brake overcomes) and ``cbf+limits+governor``
(the CBF-QP filter with the governor's brake as its backup: the braking theorem certifies it), and
``governor+walkway``, ``governor+random_walk``, ``governor+pursuit``: ``apf+limits+governor`` with a
person (``apf_envs.moving``, 1.6 m/s) on a walkway across the arms, on a random walk, or pursuing the
nearest link; an oracle contact of only a body with arms at rest is counted apart (``oracle_passive``:
the braking theorem's permitted contact, ``apf_envs.braking``, "Moving bodies"), as is the env's
``passive_contact``.
Policies: ``uniform`` in the action box, ``bang-bang`` (each entry -1 or +1 at random every step),
``push`` (one random corner of the box per env, held for a block of 200 steps) and ``chaser``
(every joint driven against the avoidance torque of a wide-range APF field, rho = 1 m, i.e.
toward the nearest other body; the push where that field is zero).

On a fraction ``--oracle-rate`` of states (at least 1 %) an independent exact audit, the tests'
oracle (``tests/oracle/safety.py``: numpy separating-axis geometry, not the kernel), measures
every pair of bodies that can meet (the guarded pairs and each first link against its mount)
and every joint against its limits. Per cell it reports: env steps; steps certified (the
fraction); steps certified while the env's own audit has a cost on a certified arm (every
step: must be 0 under the energy theorem, whose conclusion includes every guarded term's
D - r > 0; the braking theorem concludes on exact distances, and an envelope cost there is
reported, not a failure); certified-but-contact (a state the oracle finds in contact while an involved
arm's certificate is "certified": must be 0); cost steps (any arm's ``cost``: a guarded term at
D - r <= 0, an exact contact or a joint at its limit) and exact contact steps
(``exact_clearance <= 0``), every step; fallback and unguarded periods; the oracle's contacts
on its sample; steps whose only failed premise was the audit
(``certificate_premises == AUDIT``: the theorem's other premises held and the audit disagreed,
must be 0); steps with a torque over a limit before clipping (``torque_saturated``); exceptions;
and env steps per second. With ``--reintegrate R`` (the governor's cells without the CBF filter,
whose torque is solved per period, or a disturbance, whose uncapped brake is discontinuous at
rest), at a fraction R of vector steps one env's period is re-integrated by Radau at 1e-10
from its start under the law it ran (``reintegrate_period``):
``reintegrated``, those whose continuous trajectory left the safe set at an instant checked
(``reintegrated_outside``) and of them those the env certified (``certified_but_left``), all
must be 0.

``python benchmarks/certificate_audit.py --steps 20000`` is a smoke run; the committed table
(docs/limits.md) is from ``--steps 400000 --json docs/data/certificate_audit.json --resume``
(``--resume`` skips the cells already in the JSON file: a killed run continues).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import traceback

import gymnasium as gym
import numpy as np

import apf_envs  # noqa: F401  (registers the gym ids)
from apf_envs import certificate as cert
from apf_envs.shield import APFShield

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from tests.oracle import dynamics as odyn  # noqa: E402
from tests.oracle import safety as osafe  # noqa: E402

BLOCK = 200
POLICIES = ("uniform", "bang-bang", "push", "chaser")
RANDOMIZE = dict(base_x=(-0.2, 0.2), obstacle_xy=(-0.05, 0.05), mass_scale=(0.8, 1.2))
CONFIGS = {
    "apf": dict(task="random", control="torque", tau_max=200.0),
    "apf+limits+governor": dict(task="random", control="torque", tau_max=200.0, limits=True, governor="braking"),
    "apf+limits+split": dict(task="random", control="torque", tau_max=200.0, limits=True, governor="braking_split"),
    "cbf+limits": dict(task="random", control="torque", tau_max=200.0, limits=True, shield="cbf"),
    "randomized": dict(task="random", control="torque", tau_max=200.0, randomize=RANDOMIZE),
    "disturbance": dict(task="random", control="torque", tau_max=200.0,
                        disturbance=dict(kind="step", magnitude=5.0, start=0.0)),
    "arms8x6": dict(scene="arms8x6", task="crossing", control="torque", tau_max=200.0),
    "governor+disturbance": dict(task="random", control="torque", tau_max=200.0, limits=True, governor="braking",
                                 disturbance=dict(kind="step", magnitude=0.3, start=0.0)),
    "cbf+limits+governor": dict(task="random", control="torque", tau_max=200.0, limits=True, shield="cbf",
                                governor="braking"),
}
# moving bodies (issue 26): a person in the cell at 1.6 m/s under the governor, on a walkway across the arms, on a
# random walk, and pursuing the nearest link (the scripted adversary)
_BOX = ((-3.0, 0.3), (3.0, 3.5))
BODIES = {
    "walkway": dict(start=(-2.9, 2.0), waypoints=((2.9, 2.0),), workspace=_BOX),
    "random_walk": dict(start=(0.0, 3.3), motion="random_walk", workspace=_BOX),
    "pursuit": dict(start=(0.0, 3.3), motion="pursuit", workspace=_BOX),
}
for _name, _body in BODIES.items():
    CONFIGS[f"governor+{_name}"] = dict(CONFIGS["apf+limits+governor"], bodies=[_body])


class _Chaser(APFShield):
    """A wide APF field: its avoidance torque points away from every body within 1 m."""

    rho = 1.0


def oracle_distances(scene, q, pairs, trim=None):
    """The oracle's exact distances [m] of body ``pairs`` (P, 2) at configuration q: every body's
    pose by the numpy kinematics (``tests/oracle/dynamics.py``), then separating-axis geometry."""
    centers, angles = [], []
    for arm, sl in zip(scene.arms, scene.arm_slices):
        kin = odyn.forward_kinematics(arm, q[sl])
        centers.append(np.asarray(kin.centers))
        angles.append(np.asarray(kin.angles))
    obs = scene.obstacles
    centers = np.concatenate(centers + [np.array([o.center for o in obs])])
    angles = np.concatenate(angles + [np.array([o.angle for o in obs])])
    return osafe.pair_distance(centers, angles, scene.body_sizes(), pairs, trim=trim, shapes=scene.body_shapes())


def oracle_contacts(scene, q):
    """The oracle's exact audit of one state: (min distance over every pair that can meet [m],
    the pairs' (a, b) body indices at <= 0, any joint at or past a limit)."""
    pairs, trim = scene.audit_pairs()
    d = oracle_distances(scene, q, pairs, trim)
    lo, hi = scene.joint_limit_vectors()
    joint = bool(np.any(q <= lo) or np.any(q >= hi))
    return float(d.min()), pairs[d <= 0], joint


def reintegrate_period(core, b, y0, cmd, braked, instants: int = 6) -> float:
    """Env b's last period re-integrated by Radau at 1e-10 from its start y0 under the law it ran
    (the blend with the held command ``cmd``, or the brake alone where ``braked``): the smallest
    braking margin of the continuous trajectory (``sampled_data.margins``, the oracle's exact
    clearances and the env's own governor) at ``instants`` instants inside it and at its end."""
    from scipy.integrate import solve_ivp

    from apf_envs import kernel
    from benchmarks.sampled_data import _rhs, margins

    sim, gov = core.sim, core._governors[b]
    if braked:
        act = np.zeros(sim.scene.nq)
        act[:2] = np.broadcast_to(core._governing.brake_action, (core.num_envs, 2))[b]
        f = _rhs(sim, sim._governor_model, kernel.BRAKE, act, env=b)
    else:
        f = _rhs(sim, sim._model, sim._mode, cmd, env=b)
    sol = solve_ivp(f, (0.0, sim.ctrl_dt), y0, method="Radau", rtol=1e-10, atol=1e-10, dense_output=True)
    return min(min(margins(gov, sim.scenes[b], sol.sol(t))) for t in np.linspace(0.0, sim.ctrl_dt, instants + 2)[1:])


def run_cell(config: str, policy: str, steps: int, num_envs: int, seed: int, oracle_rate: float,
             reintegrate: float = 0.0) -> dict:
    kwargs = dict(CONFIGS[config])
    # the governed periods the reference integrator can replay: the blend of the held command (no filter)
    # (not under a disturbance: the uncapped brake's discontinuity at rest stalls an implicit integrator)
    replay = (kwargs.get("governor") in ("braking", "braking_split") and kwargs.get("shield") != "cbf"
              and "disturbance" not in kwargs and "bodies" not in kwargs)  # (with a body: tests/test_moving.py)
    env = gym.make_vec("apf_envs/PlanarArms-v0", num_envs=num_envs, vectorization_mode="vector_entry_point",
                       **kwargs)
    core = env.unwrapped._task
    scene = core.scene
    owner = np.concatenate([scene.link_owner(), np.full(len(scene.obstacles), -1)])
    chaser = _Chaser(scene) if policy == "chaser" else None
    rng = np.random.default_rng(seed)
    shape = (num_envs,) + env.single_action_space.shape
    row = dict(config=config, policy=policy, env_steps=0, certified=0, void=0, none=0, certified_but_contact=0,
               certified_with_cost=0, contact_steps=0, exact_contact_steps=0, fallback_steps=0, unguarded_steps=0,
               oracle_states=0, oracle_contacts=0, oracle_min_m=math.inf, audit_only_void=0,
               torque_saturated=0, exceptions=0, premises={}, reintegrated=0, reintegrated_outside=0,
               certified_but_left=0, passive_contact_steps=0, oracle_passive=0, wall_s=0.0)
    env.reset(seed=seed)
    t0 = time.perf_counter()
    push = np.where(rng.random(shape) < 0.5, -1.0, 1.0).astype(np.float32)
    k = 0
    while row["env_steps"] < steps:
        if k % BLOCK == 0:
            push = np.where(rng.random(shape) < 0.5, -1.0, 1.0).astype(np.float32)
        if policy == "uniform":
            a = rng.uniform(-1.0, 1.0, shape).astype(np.float32)
        elif policy == "bang-bang":
            a = np.where(rng.random(shape) < 0.5, -1.0, 1.0).astype(np.float32)
        elif policy == "push":
            a = push
        else:
            tau = chaser(core.sim.q).torque.reshape(shape)
            a = np.where(tau != 0, -np.sign(tau), push).astype(np.float32)
        check = replay and rng.random() < reintegrate
        if check:  # one env's period, to re-integrate: its start and held command
            b = int(rng.integers(num_envs))
            y0 = core.sim.state_array[b].copy()
            cmd = core.command(core.check_actions(a, ~core.done)[0])[b].copy()  # a done arm's entries are 0
        try:
            _, _, term, trunc, info = env.step(a)
        except Exception:  # counted, never expected: an admissible action must not raise
            row["exceptions"] += 1
            traceback.print_exc()
            env.reset(seed=int(rng.integers(1 << 30)))
            k += 1
            continue
        k += 1
        row["env_steps"] += num_envs
        arms = info["arms"] if "arms" in info else None
        code = _per_arm(info, arms, "certificate", core)
        prem = _per_arm(info, arms, "certificate_premises", core)
        row["certified"] += int(np.sum(np.all(code == cert.CERTIFIED, axis=1)))
        row["void"] += int(np.sum(np.any(code == cert.VOID, axis=1)))
        row["none"] += int(np.sum(np.all(code == cert.NONE, axis=1)))
        row["audit_only_void"] += int(np.sum(np.any(prem == cert.AUDIT, axis=1)))
        for name, bit in cert.PREMISES.items():
            row["premises"][name] = row["premises"].get(name, 0) + int(np.sum(np.any(prem & bit, axis=1)))
        row["contact_steps"] += int(np.sum(info["cost"] > 0))
        cost = _per_arm(info, arms, "cost", core)
        row["certified_with_cost"] += int(np.sum(np.any((code == cert.CERTIFIED) & (cost > 0), axis=1)))
        if "exact_clearance" in info:
            row["exact_contact_steps"] += int(np.sum(info["exact_clearance"] <= 0))
        row["fallback_steps"] += int(np.sum(info["fallback"]))
        if "unguarded" in info:
            row["unguarded_steps"] += int(np.sum(info["unguarded"]))
        if "torque_saturated" in info:
            row["torque_saturated"] += int(np.sum(info["torque_saturated"]))
        if "passive_contact" in info:
            row["passive_contact_steps"] += int(np.sum(info["passive_contact"]))
        if check and not (term[b] or trunc[b]):  # (an ended episode's state is its reset's)
            low = reintegrate_period(core, b, y0, cmd, bool(info["braked"][b]))
            row["reintegrated"] += 1
            row["reintegrated_outside"] += int(low < -1e-9)  # Radau's own error in a margin is about 1e-9
            row["certified_but_left"] += int(low < -1e-9 and bool(np.all(code[b] == cert.CERTIFIED)))
        sample = np.flatnonzero(rng.random(num_envs) < oracle_rate)
        q = core.sim.q
        for b in sample:
            oracle_state(row, core, b, q[b], code[b], owner)
    row["wall_s"] = time.perf_counter() - t0
    env.close()
    return row


def oracle_state(row, core, b, q, code, owner=None) -> None:
    """The oracle's audit of env b's state q into ``row`` (``oracle_states``, ``oracle_min_m``,
    ``oracle_passive``, ``oracle_contacts``, ``certified_but_contact``): a contact of only moving bodies with
    arms at rest is passive (the braking theorem's permitted contact); any other, or a joint at a limit, is
    a contact, and certified-but-contact where an involved arm's ``code`` (n_arms certificates) is
    certified. ``owner``: each body's arm (-1: an obstacle)."""
    scene = core.scene
    if owner is None:
        owner = np.concatenate([scene.link_owner(), np.full(len(scene.obstacles), -1)])
    world = core.world_scene(b)  # (its moving bodies where they are)
    dmin, touching, joint = oracle_contacts(world, q)
    row["oracle_states"] += 1
    row["oracle_min_m"] = min(row["oracle_min_m"], dmin)
    bodies = scene.n_links + np.asarray(world.moving, dtype=int)
    if len(touching) and not joint and np.isin(touching[:, 1], bodies).all() and np.all(core.sim.dq[b] == 0):
        row["oracle_passive"] += 1
    elif len(touching) or joint:
        row["oracle_contacts"] += 1
        involved = set(owner[touching.ravel()]) - {-1}
        if joint:
            involved |= set(range(len(scene.arms)))
        if any(code[i] == cert.CERTIFIED for i in involved):
            row["certified_but_contact"] += 1


def _per_arm(info, arms, key, core):
    """(N, n_arms) values of a per-arm key from the vector env's info (its ``arms`` sub-dict)."""
    if arms is not None:
        return np.stack([np.asarray(arms[a][key]) for a in core.agents], axis=1)
    return np.asarray(info[key])[:, None]


HEADER = ("| config | policy | env steps | certified | certified, cost > 0 (env audit) | certified but contact "
          "(oracle) | cost steps | exact contact steps | passive contacts (env, oracle) | fallback (unguarded) "
          "| oracle states (contacts) | oracle min m | audit-only void | torque over a limit | exceptions "
          "| env steps/s |")


def markdown(rows) -> str:
    lines = [HEADER, "|" + "---|" * 16]
    for r in rows:
        lines.append(f"| {r['config']} | {r['policy']} | {r['env_steps']:,} | {r['certified'] / r['env_steps']:.4f} | "
                     f"{r['certified_with_cost']} | {r['certified_but_contact']} | {r['contact_steps']:,} | "
                     f"{r['exact_contact_steps']:,} | {r.get('passive_contact_steps', 0):,}, "
                     f"{r.get('oracle_passive', 0):,} | {r['fallback_steps']:,} ({r['unguarded_steps']:,}) | "
                     f"{r['oracle_states']:,} ({r['oracle_contacts']:,}) | {r['oracle_min_m']:.4g} | "
                     f"{r['audit_only_void']} | {r['torque_saturated']:,} | {r['exceptions']} | "
                     f"{r['env_steps'] / r['wall_s']:,.0f} |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=400_000, help="env steps per cell")
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--oracle-rate", type=float, default=0.02, help="fraction of states the oracle audits (>= 0.01)")
    p.add_argument("--reintegrate", type=float, default=0.0, help="fraction of vector steps at which one env's "
                   "governed period is re-integrated by Radau (the governor's configs without the CBF filter)")
    p.add_argument("--configs", nargs="*", default=list(CONFIGS), choices=list(CONFIGS))
    p.add_argument("--policies", nargs="*", default=list(POLICIES), choices=list(POLICIES))
    p.add_argument("--json", default=None, help="write the rows here (and read them with --resume)")
    p.add_argument("--resume", action="store_true", help="skip the cells already in --json")
    p.add_argument("--from-json", default=None, help="only print the table of a saved --json")
    args = p.parse_args(argv)
    if args.from_json:
        with open(args.from_json) as f:
            print(markdown(json.load(f)))
        return
    if not 0.01 <= args.oracle_rate <= 1:
        p.error(f"--oracle-rate must be in [0.01, 1], got {args.oracle_rate}")
    rows = []
    if args.resume and args.json and os.path.exists(args.json):
        with open(args.json) as f:
            rows = json.load(f)
    done = {(r["config"], r["policy"]) for r in rows}
    for config in args.configs:
        for policy in args.policies:
            if (config, policy) in done:
                continue
            row = run_cell(config, policy, args.steps, args.num_envs, args.seed, args.oracle_rate, args.reintegrate)
            rows.append(row)
            print(markdown([row]).splitlines()[-1], flush=True)
            if args.json:
                with open(args.json, "w") as f:
                    json.dump(rows, f, indent=1)
    print(markdown(rows))


if __name__ == "__main__":
    main()
