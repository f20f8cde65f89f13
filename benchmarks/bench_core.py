"""Core speed figures (a benchmark, not a test): run ``python benchmarks/bench_core.py``.

Prints, on the paper scene:

- one closed-loop evaluation (kinematics, M, C dq, the shield's tau_avoid, ddq) by the
  compiled kernel, with and without broadphase culling, and the shield's share of it (the
  evaluation less the same evaluation with no shield), at a mid-run configuration where the
  arms are close (states batched, so call overhead is amortized: per-state figures);
- the shields' ``evaluate`` (``APFShield.evaluate``, ``SphereShield.evaluate``: the kernel's
  ``shield_batch`` called from Python), one state per call;
- Pinocchio's mass matrix plus bias forces (``crba`` + ``nonLinearEffects``) for a 4-link
  planar chain, one call each from Python (if ``pin`` is installed): the yardstick of the
  issue's target (one shield evaluation within 10x of it);
- simulated seconds per wall second of ``Simulator`` (one state) for each scheme and shield.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from apf_envs import kernel
from apf_envs.integrate import SCHEMES, Simulator, VecSimulator
from apf_envs.paper import run_method
from apf_envs.scene import paper_scene
from apf_envs.shield import APFShield, SphereShield


def best_of(fn, repeat=5, number=200):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t) / number)
    return min(times)


def kernel_eval(scene, shield, q, cull, n=512):
    """Per-state time of one compiled closed-loop evaluation [s]."""
    vec = VecSimulator(scene, shield)
    nq = scene.nq
    Y = np.zeros((n, 2 * nq + 1))
    Y[:, :nq] = q
    Y[:, nq: 2 * nq] = 0.5
    act = np.tile(scene.flat(scene.goals), (n, 1))
    g = max(vec.n_terms, 1)
    buf = np.zeros((n, kernel.scratch_size(nq, vec._max_dof, vec.n_terms)))
    ev = kernel.EvalOut(np.zeros((n, nq)), np.zeros((n, nq)), np.zeros((n, g)), np.zeros((n, g)), np.zeros((n, 6)))
    world = kernel.world_of(scene, vec._model, n)
    cfg = vec._cfg._replace(cull=cull, hdamp=0.0)

    def call():
        kernel.eval_batch(vec._model, world, cfg, Y, act, buf, ev)

    call()
    return best_of(call, repeat=5, number=20) / n


def pinocchio_chain():
    """Seconds per crba + nonLinearEffects of a 4-link planar chain, or None without pin."""
    try:
        import pinocchio as pin
    except ImportError:
        return None
    model = pin.Model()
    parent = 0
    for j in range(4):
        placement = pin.SE3(np.eye(3), np.array([0.5 if j else 0.0, 0.0, 0.0]))
        parent = model.addJoint(parent, pin.JointModelRZ(), placement, f"j{j}")
        inertia = pin.Inertia.FromBox(1.0, 0.5, 0.1, 0.1)
        model.appendBodyToJoint(parent, inertia, pin.SE3(np.eye(3), np.array([0.25, 0.0, 0.0])))
    data = model.createData()
    q, v = np.full(4, 0.3), np.full(4, 0.5)

    def call():
        pin.crba(model, data, q)
        pin.nonLinearEffects(model, data, q, v)

    call()
    return best_of(call, repeat=5, number=2000)


def sim_speed(shield, integrator, duration):
    scene = paper_scene()
    sim = Simulator(scene, shield=shield, integrator=integrator)
    goal = scene.flat(scene.goals)
    sim.reset()
    sim.step(goal)  # compile outside the timing
    sim.reset()
    t = time.perf_counter()
    for _ in range(int(round(duration / sim.ctrl_dt))):
        sim.step(goal)
    return duration / (time.perf_counter() - t)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=15.0, help="simulated seconds per Simulator figure")
    args = parser.parse_args(argv)
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}")
    scene = paper_scene()
    q = run_method(scene, "apf", duration=2.9)["q"][-1]  # t = 2.9 s: the two end links about to meet
    print("\none closed-loop evaluation of the paper scene (compiled kernel, per state, batched):")
    none = kernel_eval(scene, None, q, True)
    print(f"  dynamics only (no shield):               {none * 1e6:6.2f} us")
    for name, cls in (("apf", APFShield), ("spheres", SphereShield)):
        n_terms = cls(scene).n_pairs
        for cull in (False, True):
            t = kernel_eval(scene, name, q, cull)
            print(f"  shield {name:8s} ({n_terms:3d} terms), culling {'on ' if cull else 'off'}: {t * 1e6:6.2f} us "
                  f"(shield share {max(t - none, 0.0) * 1e6:5.2f} us)")
    print("\nthe shields' evaluate (the compiled kernel.shield_batch, from Python), one state per call:")
    for cls in (APFShield, SphereShield):
        shield = cls(scene)
        kins = shield.kinematics(q)
        per = best_of(lambda shield=shield, kins=kins: shield.evaluate(kins))
        print(f"  {cls.__name__:12s} {shield.n_pairs:4d} terms: {per * 1e6:7.1f} us per evaluation")
    pin_t = pinocchio_chain()
    if pin_t is None:
        print("\nPinocchio not installed: no yardstick")
    else:
        print(f"\nPinocchio crba + nonLinearEffects, 4-link chain, from Python: {pin_t * 1e6:.2f} us per call pair")
    print("\nSimulator, one state, the paper run (PD law):")
    for integrator in SCHEMES:
        for shield in ("apf", "spheres", None):
            print(f"  {integrator:8s} shield {shield!s:8s}: {sim_speed(shield, integrator, args.duration):7.1f} "
                  "simulated s per wall s")


if __name__ == "__main__":
    main()
