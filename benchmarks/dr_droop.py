"""What the randomized worlds ask of a controller (issue 25; a benchmark, not a test): the joint-target
offset that holds each held-out episode's plant at its goal, and the PD law's success under each
part of ``--domain-randomization`` alone.

Run ``python benchmarks/dr_droop.py --json docs/data/dr_droop.json`` (100 episodes for the offsets, 30 per
PD row: about 5 minutes on one core) or ``--episodes 10 --pd-episodes 0`` for a smoke run.

**The static offset.** The impedance law (eq. (6a) with the model's gravity compensation) applies
``tau = -A (q - q^d) - B dq + g_model(q)``. At rest at the goal the plant needs ``g_plant(goal)``, so a
target ``q^d = goal + delta`` holds it there iff ``A delta = g_plant(goal) - g_model(goal)``, up to the
Coulomb friction the joint can hold (``|A delta - residual| <= coulomb``). The smallest such ``|delta|``
per joint is ``max(|residual| - coulomb, 0) / A``. ``g_plant`` comes from Pinocchio (the plant's
masses at its centres of mass), ``g_model`` from ``apf_envs.dynamics.gravity`` on the world the
controller knows, both independent of the simulator's compiled gravity. An episode is statically
feasible when every joint's offset is within ``target_range`` (what a full action commands), and the
PD law (offset 0) can succeed only when every arm's ``||delta_i|| < success_tol``.

**The PD rows.** The PD law (``a = 0``) with the APF shield on the crossing task, with only one part of
the randomization at a time (the world; the plant's masses; its centres of mass; its inertias; its
viscous and its Coulomb friction), then all of it.
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np

import apf_envs  # noqa: F401  (registers the gym ids)
from apf_envs.dynamics import gravity
from train.common import DOMAIN_RANDOMIZATION, TaskArgs

SEED0 = 10_000  # train.evaluate's held-out seeds


def pin_plant(arm, masses, com, inertias, g0: float = 9.81):
    """Pinocchio's planar chain with ``arm``'s geometry, the given link masses at ``com`` (fractions of
    each link's length) and inertias about them, gravity along -y (the tests' plant oracle too)."""
    import pinocchio as pin

    model = pin.Model()
    parent = 0
    for j, length in enumerate(arm.lengths):
        at = np.array([arm.base[0], arm.base[1], 0.0]) if j == 0 else np.array([arm.lengths[j - 1], 0.0, 0.0])
        parent = model.addJoint(parent, pin.JointModelRZ(), pin.SE3(np.eye(3), at), f"joint_{j}")
        inertia = float(inertias[j])
        model.appendBodyToJoint(parent, pin.Inertia(float(masses[j]), np.array([com[j] * length, 0.0, 0.0]),
                                                    np.diag([inertia] * 3)), pin.SE3.Identity())
    model.gravity = pin.Motion(np.array([0.0, -g0, 0.0]), np.zeros(3))
    return model


def pin_gravity(arm, masses, com, q, g0: float) -> np.ndarray:
    """Pinocchio's g(q) of ``pin_plant`` (the inertias do not enter it)."""
    import pinocchio as pin

    model = pin_plant(arm, masses, com, np.ones(len(arm.lengths)), g0)
    return np.asarray(pin.computeGeneralizedGravity(model, model.createData(), np.asarray(q, dtype=float)))


def offsets(episodes: int) -> dict:
    """Per held-out episode of the randomized crossing task: the largest joint offset [rad] and each
    arm's offset norm that hold its plant at its goal (module docstring)."""
    kwargs = TaskArgs(domain_randomization=True).env_kwargs()
    env = gym.make("apf_envs/PlanarArms-v0", **kwargs)
    core = env.unwrapped._task
    worst, arm_norms = [], []
    for k in range(episodes):
        env.reset(seed=SEED0 + k)
        sim, world = core.sim, core.sim.scenes[0]
        goal = np.concatenate(env.unwrapped.goals())
        masses, com, coulomb = sim._world.masses[0], sim._world.com[0], sim._world.friction[0][1]
        need = []
        for arm, sl, A in zip(world.arms, world.arm_slices, world.stiffness):
            residual = (pin_gravity(arm, masses[sl], com[sl], goal[sl], world.gravity)
                        - gravity(arm, goal[sl], world.gravity))
            need.append(np.maximum(np.abs(residual) - coulomb[sl], 0.0) / np.asarray(A))
        worst.append(float(max(n.max() for n in need)))
        arm_norms.append([float(np.linalg.norm(n)) for n in need])
    worst, arm_norms = np.array(worst), np.array(arm_norms)
    tol, reach = core.config.success_tol, core.config.target_range
    return {"episodes": episodes, "target_range_rad": reach, "success_tol_rad": tol,
            "max_joint_offset_rad": {"median": float(np.median(worst)), "p90": float(np.percentile(worst, 90)),
                                     "max": float(worst.max())},
            "statically_feasible": float(np.mean(worst <= reach)),
            "pd_can_succeed": float(np.mean((arm_norms < tol).all(axis=1))),
            "per_episode_max_joint_offset_rad": worst.round(4).tolist()}


def pd_rows(episodes: int) -> list[dict]:
    """The PD law's success on ``episodes`` held-out episodes with one part of the randomization at a time."""
    from agents.pd import PDAgent
    from train.evaluate import run_episode

    base = TaskArgs().env_kwargs()
    mismatch = DOMAIN_RANDOMIZATION["mismatch"]
    cells = [("nominal", {}), ("world", {"randomize": DOMAIN_RANDOMIZATION["randomize"]})]
    cells += [(f"plant: {key}", {"mismatch": {key: mismatch[key]}}) for key in mismatch]
    cells += [("all (--domain-randomization)", dict(DOMAIN_RANDOMIZATION))]
    rows = []
    for name, extra in cells:
        env = gym.make("apf_envs/PlanarArms-v0", max_episode_steps=base["max_cycles"], **{**base, **extra})
        agent = PDAgent(env.unwrapped.scene, mode=env.unwrapped.config.control)
        t0 = time.perf_counter()
        eps = [run_episode(env, agent, SEED0 + k) for k in range(episodes)]
        final = np.array([e["final_error_rad"] for e in eps])
        rows.append({"randomized": name, "episodes": episodes,
                     "success_rate": float(np.mean([e["success"] for e in eps])),
                     "median_final_error_rad": float(np.median(final)),
                     "contact_episodes": int(sum(e["collision_steps"] > 0 for e in eps)),
                     "wall_s": round(time.perf_counter() - t0, 1)})
        print(f"PD, {name}: success {rows[-1]['success_rate']:.2f}, median final error "
              f"{rows[-1]['median_final_error_rad']:.3f} rad", flush=True)
    return rows


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=100, help="held-out episodes for the static offsets")
    parser.add_argument("--pd-episodes", type=int, default=30, help="episodes per PD row (0: no PD rows)")
    parser.add_argument("--json", default=None, help="write the figures here")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.pd_episodes < 0:
        parser.error(f"--pd-episodes must be >= 0, got {args.pd_episodes}")
    out = {"offsets": offsets(args.episodes)}
    o = out["offsets"]
    print(f"static offset that holds the plant at its goal, largest joint, {o['episodes']} episodes: median "
          f"{o['max_joint_offset_rad']['median']:.3f} rad, p90 {o['max_joint_offset_rad']['p90']:.3f}, max "
          f"{o['max_joint_offset_rad']['max']:.3f} (target_range {o['target_range_rad']:g}); statically feasible "
          f"{o['statically_feasible']:.2f}; the PD law (offset 0) within success_tol {o['pd_can_succeed']:.2f}",
          flush=True)
    out["pd"] = pd_rows(args.pd_episodes) if args.pd_episodes else []
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
