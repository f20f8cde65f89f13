"""How the fast scheme's sim_dt was chosen: each method on the paper scene for 15 s with the
reference integrator, then the fast scheme at several sim_dt, and their disagreement.

    python benchmarks/integrator_sweep.py [--methods apf spheres none] [--duration 15]
"""

from __future__ import annotations

import argparse

from apf_envs.integrate import UnsafeStepError
from apf_envs.paper import compare, run_method
from apf_envs.scene import paper_scene


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--methods", nargs="+", default=["apf", "spheres", "none"])
    parser.add_argument("--duration", type=float, default=15.0)
    parser.add_argument("--sim-dts", type=float, nargs="+", default=[0.002, 0.0025, 0.005, 0.01])
    args = parser.parse_args(argv)
    scene = paper_scene()
    print("| method | integrator | steps (rejected) | wall s | final q diff rad | max q diff rad | min exact clearance diff m |")
    print("|---|---|---|---|---|---|---|")
    for m in args.methods:
        shield = None if m == "none" else m
        ref = run_method(scene, shield, args.duration, integrator="reference")
        print(f"| {m} | reference (Radau) | {ref['integrator_steps']} | {ref['wall_s']:.1f} | - | - | - |")
        for dt in args.sim_dts:
            try:
                run = run_method(scene, shield, args.duration, sim_dt=dt)
            except UnsafeStepError as err:
                print(f"| {m} | RK4 {dt:g} s | failed: {err} | | | | |")
                continue
            c = compare(run, ref)
            print(f"| {m} | RK4 {dt:g} s | {run['integrator_steps']} ({run['rejected_steps']}) | {run['wall_s']:.1f} | "
                  f"{c['final_q_max_abs_diff_rad']:.1e} | {c['q_max_abs_diff_rad']:.1e} | "
                  f"{c['min_exact_clearance_diff_m']:.1e} |")


if __name__ == "__main__":
    main()
