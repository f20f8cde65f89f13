"""Sampled-data check of the braking governor (issue 23, item 3; a benchmark, not a test): are
the governed periods safe for the continuous-time plant, between samples too?

The governor decides on the simulator's state at a period's end. This script re-integrates
sampled periods of the governed env (``limits=True, governor="braking"``, torque mode at
``tau_max``, 30 N m by default: at 200 N m the governor brakes nearly every period from rest;
the APF shield, and no shield) from the period's start state with the
law the period ran under (the policy's torque with the shield and the limits for a kept
period under the blend, the brake for a braked one: the same compiled right-hand side,
``kernel.eval_batch``)
by scipy's Radau at rtol = atol = 1e-10 with dense output, and reports per cell:

- kept periods (run under the blend: ``blended`` of them with the brake taking part, lambda < 1) and
  braked ones (run again under the brake alone) re-integrated;
- periods whose continuous end state is outside the safe set S (a braking margin < 0), of them
  those the simulator's own end state put inside (the sampled-data gap);
- periods with an instant of the continuous trajectory outside S (``outside_inside``, of ``--dense``
  instants inside the period; margins below -1e-9, about Radau's own error at 1e-10) and the smallest
  margin at those instants (``min_margin_inside``): the blend's theorem says none and >= 0;
- periods with an exact overlap or a joint past its limit at any of those instants (the tests'
  oracle geometry, ``tests/oracle/safety.py``);
- the largest difference between the simulated and the continuous end state (q, dq);
- kept periods whose reported margin (the simulated end's) exceeds the continuous end's by more than
  1e-9 (``estimate_short``), and the least the continuous margin exceeded the reported one by
  (``min_spare``, [m] or [rad]: negative where the simulation overstated it).

Policies: uniform in the action box, bang-bang and constant push (one corner held 100
periods: the fastest approach to the safe set's boundary the env produces). ``--starts boundary``
starts every period afresh on the boundary of S (``boundary_state``: the binding clearance's
steepest descent, at the speed that puts the margin at 0, scaled by a uniform draw in [0, 1]).
``python benchmarks/sampled_data.py --periods 200`` is a smoke run; ``--json PATH --resume``
continues a killed run; ``--sim-dt`` sets the env's integrator step. The committed runs
(docs/limits.md): under the blend, ``--periods 1000`` (docs/data/sampled_data_blend.json) and
``--periods 2000 --starts boundary`` (sampled_data_blend_boundary.json); sampled_data.json,
sampled_data_boundary.json and its two seeds are the step-doubling governor's (stop 31), whose
columns included ``max_error_ratio``; sampled_data_seed1.json and sampled_data_dt2ms.json are from
the governor before it (one semi-implicit step a period).

``--authority`` prints instead why no margin that ignores the period's own torque can close the
gap: how fast the motors can raise sqrt(2 KE) (``beta``, sampled over configurations and the
torque box's corners) against how fast the brake lowers it (``kappa``), and the clearance a
state would need so that *any* torque within the limits held for a check interval h keeps every
instant in the safe set: ``(alpha_A + alpha_max) (v h + beta h^2 / 2 + S((v + beta h)^2 / 2))``
at sqrt(2 KE) = v.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import gymnasium as gym
import numpy as np
from scipy.integrate import solve_ivp

import apf_envs  # noqa: F401  (registers the gym ids)
from apf_envs import kernel
from apf_envs.dynamics import mass_matrix

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from benchmarks.certificate_audit import oracle_contacts, oracle_distances  # noqa: E402

POLICIES = ("uniform", "bang-bang", "push")
SHIELDS = ("apf", "none")


def _rhs(sim, model, mode, act, gov_row=None, env=0):
    """The compiled closed-loop right-hand side of env ``env``'s world under ``model`` and ``mode``
    (governed: the blend, if the simulator's world is); ``gov_row``: that world's ``World.gov`` row
    replaced by this one (``()``: ungoverned, the period's law alone)."""
    nq = sim.scene.nq
    cfg = sim._cfg._replace(mode=mode, scheme=kernel.RK4, cull=True, hdamp=0.0)
    g = max(cfg.n_gap, 1)
    ev = kernel.EvalOut(np.zeros((1, nq)), np.zeros((1, nq)), np.zeros((1, g)), np.zeros((1, g)), np.zeros((1, 6)))
    buf = np.zeros((1, sim._buf.shape[1]))
    world = kernel.World(*(np.ascontiguousarray(f[env:env + 1]) for f in sim._world))
    if gov_row is not None:
        world = world._replace(gov=np.ascontiguousarray(np.asarray(gov_row, dtype=float).reshape(1, -1)))
    act = np.ascontiguousarray(act[None], dtype=float)

    def f(t, y):
        kernel.eval_batch(model, world, cfg, np.ascontiguousarray(y)[None], act, buf, ev)
        return np.concatenate((y[nq:2 * nq], ev.DDQ[0], ev.OUT[0, 1:2]))

    return f


def run_cell(shield: str, policy: str, periods: int, seed: int, dense: int, tau_max: float, task: str,
             sim_dt: float | None = None, starts: str = "episode") -> dict:
    env = gym.make("apf_envs/PlanarArms-v0", task=task, control="torque", tau_max=tau_max, limits=True,
                   governor="braking", shield=None if shield == "none" else shield, sim_dt=sim_dt)
    core = env.unwrapped._task
    sim, gov, scene = core.sim, core.governor, core.scene
    rng = np.random.default_rng(seed)
    row = dict(shield=shield, policy=policy, task=task, tau_max=tau_max, starts=starts, kept=0, braked=0, end_outside=0,
               end_outside_sim_inside=0, overlap_inside=0, joint_inside=0, max_dq_end=0.0, max_q_end=0.0,
               min_margin_m=math.inf, outside_inside=0, min_margin_inside=math.inf, blended=0, estimate_short=0,
               min_spare=math.inf, wall_s=0.0)
    env.reset(seed=seed)
    push = np.sign(rng.standard_normal(env.action_space.shape)).astype(np.float32)
    t0 = time.perf_counter()
    k = 0
    while row["kept"] + row["braked"] < periods:
        if k % 100 == 0:
            push = np.sign(rng.standard_normal(env.action_space.shape)).astype(np.float32)
        if policy == "push":
            a = push
        elif policy == "bang-bang":
            a = np.sign(rng.standard_normal(env.action_space.shape)).astype(np.float32)
        else:
            a = rng.uniform(-1.0, 1.0, env.action_space.shape).astype(np.float32)
        if starts == "boundary":  # a fresh start on S's boundary, at the fastest approach times a speed in [0, 1]
            y = sim.state_array
            y[0] = boundary_state(core, gov, rng, speed=float(rng.uniform()))
            sim.restore(y, np.ones(1, dtype=bool))
        y0 = sim.state_array[0].copy()
        cmd = core.command(core.check_actions(a[None], ~core.done)[0])[0]  # a done arm's entries are 0
        _, _, term, trunc, info = env.step(a)
        k += 1
        braked = bool(info["braked"])
        if braked:
            act = np.zeros(scene.nq)
            act[:2] = np.broadcast_to(gov.brake_action, (2,))
            f = _rhs(sim, sim._governor_model, kernel.BRAKE, act)
        else:
            f = _rhs(sim, sim._model, kernel.TORQUE, cmd)
        sol = solve_ivp(f, (0.0, sim.ctrl_dt), y0, method="Radau", rtol=1e-10, atol=1e-10, dense_output=True)
        y_sim = sim.state_array[0]
        y_ref = sol.y[:, -1]
        nq = scene.nq
        row["max_q_end"] = max(row["max_q_end"], float(np.max(np.abs(y_ref[:nq] - y_sim[:nq]))))
        row["max_dq_end"] = max(row["max_dq_end"], float(np.max(np.abs(y_ref[nq:2 * nq] - y_sim[nq:2 * nq]))))
        row["braked" if braked else "kept"] += 1
        # the continuous end state against the safe set: the exact clearances by the oracle
        pair, joint = margins(gov, scene, y_ref)
        margin = min(pair, joint)
        row["min_margin_m"] = min(row["min_margin_m"], margin)
        if not braked:  # how much more margin the simulated end reported than the continuous end has
            reported = (float(info["braking_margin"]), float(info["joint_braking_margin"]))
            spare = min(pair - reported[0], joint - reported[1])
            row["min_spare"] = min(row["min_spare"], spare)
            row["estimate_short"] += int(spare < -1e-9)
            row["blended"] += int(info["governor_blend"] < 1.0)
        if margin < 0:
            row["end_outside"] += 1
            if np.all(info["braking_margin"] >= 0) and np.all(info["joint_braking_margin"] >= 0):
                row["end_outside_sim_inside"] += 1
        overlap = joint = outside = False
        for t in np.linspace(0.0, sim.ctrl_dt, dense)[1:-1]:
            yt = sol.sol(t)
            dmin, _, past = oracle_contacts(scene, yt[:nq])
            overlap |= dmin <= 0
            joint |= past
            inside = min(margins(gov, scene, yt))
            row["min_margin_inside"] = min(row["min_margin_inside"], inside)
            outside |= inside < -1e-9  # Radau's own error in a margin at 1e-10 is about 1e-9
        row["overlap_inside"] += int(overlap)
        row["joint_inside"] += int(joint)
        row["outside_inside"] += int(outside)
        if term or trunc:
            env.reset(seed=int(rng.integers(1 << 30)))
    row["wall_s"] = time.perf_counter() - t0
    return row


def guarded_clearances(scene, q) -> np.ndarray:
    """(n_arms,) each arm's smallest exact distance to a body it can meet at configuration q, by
    the tests' oracle geometry (the mount pairs are the joint limits' business)."""
    pairs = scene.pairs()
    d = oracle_distances(scene, q, pairs)
    owner = np.concatenate([scene.link_owner(), np.full(len(scene.obstacles), -1)])
    guarded = np.full(len(scene.arms), np.inf)
    for (a, b), dist in zip(pairs, d):
        for i in {owner[a], owner[b]} - {-1}:
            guarded[i] = min(guarded[i], dist)
    return guarded


def boundary_state(core, gov, rng, speed: float = 1.0):
    """A state on the boundary of S: an admissible q, dq along -M^-1 grad c (c: the clearance or
    joint room that binds: the fastest approach to it), scaled so that the smallest margin is 0;
    with ``speed`` < 1, that velocity times ``speed`` (inside S)."""
    scene = core.scene
    nq = scene.nq
    lo, hi = gov.lower, gov.upper
    while True:
        q = rng.uniform(np.maximum(lo, -math.pi) + 0.1, np.minimum(hi, math.pi) - 0.1)
        c = guarded_clearances(scene, q)
        if np.all(c > gov.margin + 0.05):
            break
    # the binding constraint at a given S: the smallest of (c_A - margin) / pa_A and (room_j - jm) / sigma_j
    room = np.minimum(q - lo, hi - q)
    pa = np.broadcast_to(gov.pair_alpha, c.shape)
    budgets = np.concatenate([(c - gov.margin) / pa, (room - gov.joint_margin) / gov.sigma])
    k = int(np.argmin(budgets))
    s_star = float(budgets[k])

    def binding(qq):
        if k < len(c):
            return guarded_clearances(scene, qq)[k]
        j = k - len(c)
        return min(qq[j] - lo[j], hi[j] - qq[j])

    grad = np.array([(binding(q + 1e-6 * e) - binding(q - 1e-6 * e)) / 2e-6 for e in np.eye(nq)])
    M = _mass(scene, q)
    dq = -np.linalg.solve(M, grad)
    ke1 = 0.5 * dq @ M @ dq
    # S(KE*) = s_star, inverted (BrakingGovernor.stopping)
    ks, kappa, kmax = gov.ke_switch, gov.kappa_net, gov.k_max
    knee = math.sqrt(2 * ks) / kmax
    ke = ks + kappa * (s_star - knee) if s_star >= knee else 0.5 * (s_star * kmax) ** 2
    return np.concatenate([q, speed * dq * math.sqrt(ke / ke1), [0.0]])


def barrier_edge_state(core, rng, dq, torque: float = 1e8):
    """A state of env 0 a hair outside an APF term's barrier, where its shield torque exceeds
    ``torque`` [N m]: two admissible configurations drawn until one is inside a barrier (D - r <= 0)
    and one outside, then 80 bisections toward it (D - r about 1e-16 m); dq (nq,) or a scalar. The
    simulator is left at that state; returns its row of ``state_array``."""
    sim, nq = core.sim, core.scene.nq
    lo, hi = core._joint_limits
    one = np.ones(sim.num_envs, dtype=bool)
    y = sim.state_array

    def gap(q):
        y[0, :nq], y[0, nq:] = q, 0.0
        sim.restore(y, one)
        return sim.gap.min()

    while True:
        q_in, q_out = (rng.uniform(np.maximum(lo, -3.0) + 0.05, np.minimum(hi, 3.0) - 0.05) for _ in range(2))
        if not (gap(q_in) <= 0 < gap(q_out)):
            continue
        for _ in range(80):
            mid = 0.5 * (q_in + q_out)
            q_in, q_out = (mid, q_out) if gap(mid) <= 0 else (q_in, mid)
        y[0, :nq], y[0, nq:2 * nq], y[0, 2 * nq:] = q_out, dq, 0.0
        sim.restore(y, one)
        if np.max(np.abs(sim.shield_torque[0])) > torque:
            return y[0].copy()


def _mass(scene, q):
    """The block-diagonal mass matrix of every arm at q."""
    M = np.zeros((scene.nq, scene.nq))
    for arm, sl in zip(scene.arms, scene.arm_slices):
        M[sl, sl] = mass_matrix(arm, q[sl])
    return M


def margins(gov, scene, y) -> tuple[float, float]:
    """The smallest braking margins over the arms, (pair [m], joint [rad]), of state y, from the
    oracle's exact clearances of each arm's guarded pairs (every pair's, for the split-travel governor) and
    the kinetic energy (each arm's, for the per-arm and split-travel governors)."""
    from tests.oracle import dynamics as odyn

    nq = scene.nq
    q, dq = y[:nq], y[nq:2 * nq]
    if gov.per_arm or gov.split:  # each arm's own KE
        ke = np.array([[float(odyn.kinetic_energy(arm, q[sl], dq[sl])) for arm, sl in zip(scene.arms,
                                                                                           scene.arm_slices)]])
    else:
        ke = np.array([0.5 * odyn.scene_speed(scene, q, dq) ** 2])
    # the split set reads every guarded pair's distance, the others each arm's smallest
    guarded = oracle_distances(scene, q, scene.pairs()) if gov.split else guarded_clearances(scene, q)
    pair, joint = gov.margins(guarded[None], q[None], ke)
    return float(pair.min()), float(joint.min())


def _margin(core, gov, scene, y):
    """The smallest braking margin (pair [m] or joint [rad]) of state y (``margins``)."""
    return min(margins(gov, scene, y))


def authority(samples: int = 3000, seed: int = 0) -> None:
    """The ``--authority`` table (module docstring) for the paper preset with its limits."""
    from apf_envs.braking import BrakingGovernor
    from apf_envs.dynamics import mass_matrix
    from apf_envs.scene import paper_scene

    scene = paper_scene(limits=True)
    gov = BrakingGovernor(scene, 0.01)
    rng = np.random.default_rng(seed)
    beta2 = 0.0  # the arms' blocks of M are independent: the squares add
    for arm, sl in zip(scene.arms, scene.arm_slices):
        w = np.asarray(arm.torque_limits, float) + gov.gravity_bound[sl]  # |tau_j - g_j| at most
        corners = w * np.array([[1 if s >> k & 1 else -1 for k in range(arm.dof)] for s in range(2 ** arm.dof)])
        worst = 0.0  # max over the box of w^T M^-1 w is at a corner (a convex quadratic)
        for _ in range(samples):
            Minv = np.linalg.inv(mass_matrix(arm, rng.uniform(-math.pi, math.pi, arm.dof)))
            worst = max(worst, float(np.max(np.einsum("ci,ij,cj->c", corners, Minv, corners))))
        beta2 += worst
    beta, pa = math.sqrt(beta2), float(gov.pair_alpha.max())
    print(f"paper preset: beta >= {beta:.4g} sqrt(J)/s (sampled), kappa = {gov.kappa:.4g} sqrt(J)/s, "
          f"alpha_A + alpha_max = {pa:.3g}")
    print("| check interval h [s] | clearance needed at rest [m] | at sqrt(2 KE) = 1 [m] | the safe set's at 1 [m] |")
    print("|---|---|---|---|")
    for h in (0.01, 1e-3, 1e-4):
        need = [pa * (v * h + beta * h * h / 2 + float(gov.stopping((v + beta * h) ** 2 / 2))) for v in (0.0, 1.0)]
        print(f"| {h:g} | {need[0]:.3g} | {need[1]:.3g} | {pa * float(gov.stopping(0.5)):.3g} |")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--periods", type=int, default=2000, help="periods re-integrated per cell")
    p.add_argument("--dense", type=int, default=12, help="instants checked inside each period")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tau-max", type=float, default=30.0, help="the policy torque of a full action [N m] (200: "
                   "full push, where the governor brakes nearly every period from rest)")
    p.add_argument("--task", default="paper", help="the env's task (paper: the paper's start, away from the walls)")
    p.add_argument("--sim-dt", type=float, default=None, help="the env's integrator step [s] (default: the env's)")
    p.add_argument("--starts", default="episode", choices=("episode", "boundary"), help="each period from where "
                   "the episode is (episode), or from a fresh state on the safe set's boundary at the fastest "
                   "approach, its speed scaled by a uniform draw in [0, 1] (boundary)")
    p.add_argument("--shields", nargs="*", default=list(SHIELDS), choices=list(SHIELDS))
    p.add_argument("--policies", nargs="*", default=list(POLICIES), choices=list(POLICIES))
    p.add_argument("--json", default=None)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--authority", action="store_true", help="print the torque-authority table and exit")
    args = p.parse_args(argv)
    if args.authority:
        return authority()
    rows = []
    if args.resume and args.json and os.path.exists(args.json):
        with open(args.json) as f:
            rows = json.load(f)
    done = {(r["shield"], r["policy"]) for r in rows}
    keys = ("shield", "policy", "kept", "blended", "braked", "end_outside", "end_outside_sim_inside", "outside_inside",
            "min_margin_inside", "overlap_inside", "joint_inside", "max_q_end", "max_dq_end", "min_margin_m",
            "estimate_short", "min_spare", "wall_s")
    print("| " + " | ".join(keys) + " |\n|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(f"{r[k]:.3g}" if isinstance(r[k], float) else str(r[k]) for k in keys) + " |")
    for shield in args.shields:
        for policy in args.policies:
            if (shield, policy) in done:
                continue
            r = run_cell(shield, policy, args.periods, args.seed, args.dense, args.tau_max, args.task, args.sim_dt,
                         args.starts)
            rows.append(r)
            print("| " + " | ".join(f"{r[k]:.3g}" if isinstance(r[k], float) else str(r[k]) for k in keys) + " |",
                  flush=True)
            if args.json:
                with open(args.json, "w") as f:
                    json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
