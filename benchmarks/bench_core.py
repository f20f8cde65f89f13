"""Core speed figures (a benchmark, not a test): run ``python benchmarks/bench_core.py``.

Prints simulated seconds per wall second of the fast scheme on the paper scene (each
shield), shield evaluations per second for both shields, and, if MuJoCo is installed,
the same simulated-seconds figure for Gymnasium's ``Reacher-v5``.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from apf_envs.integrate import DEFAULT_SIM_DT, Simulator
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


def sim_speed(shield, duration):
    scene = paper_scene()
    sim = Simulator(scene, shield=shield)
    sim.reset()
    goal = scene.flat(scene.goals)
    t = time.perf_counter()
    for _ in range(int(round(duration / sim.ctrl_dt))):
        sim.step(goal)
    return duration / (time.perf_counter() - t)


def reacher_speed(steps):
    try:
        import gymnasium as gym

        env = gym.make("Reacher-v5")
    except Exception as err:  # MuJoCo missing or broken: say so, do not fail
        return None, f"Reacher-v5 unavailable ({type(err).__name__}: {err})"
    env.reset(seed=0)
    dt = env.unwrapped.dt
    t = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    wall = time.perf_counter() - t
    env.close()
    return steps * dt / wall, f"dt = {dt} s per env step, {steps / wall:.0f} env steps/s"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=3.0, help="simulated seconds per speed figure")
    args = parser.parse_args(argv)
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}")
    scene = paper_scene()
    q = run_method(scene, "apf", duration=3.0)["q"][-1]  # a mid-run configuration: arms close together
    for cls in (APFShield, SphereShield):
        shield = cls(scene)
        kins = shield.kinematics(q)
        per = best_of(lambda shield=shield, kins=kins: shield.evaluate(kins))
        print(f"{cls.__name__:12s} {shield.n_pairs:4d} pairs: {1 / per:9.0f} evaluations/s ({per * 1e6:.0f} us each)")
    for shield in ("apf", "spheres", None):
        print(f"fast scheme (RK4, sim_dt {DEFAULT_SIM_DT * 1e3:g} ms), shield {shield!s:8s}: "
              f"{sim_speed(shield, args.duration):6.2f} simulated s per wall s")
    speed, note = reacher_speed(5000)
    if speed is None:
        print(note)
    else:
        print(f"Gymnasium Reacher-v5 (MuJoCo): {speed:6.1f} simulated s per wall s ({note})")


if __name__ == "__main__":
    main()
