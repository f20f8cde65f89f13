"""How the integrator and its sim_dt were chosen: each method on the paper scene for 15 s with
the reference integrator, then each compiled scheme (implicit, rk4) at several sim_dt, and
their disagreement (final configuration, whole run, minimum exact clearance) and cost
(integrator steps, rejected steps, closed-loop evaluations, wall time).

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
    parser.add_argument("--sim-dts", type=float, nargs="+", default=[0.0025, 0.005, 0.01])
    parser.add_argument("--schemes", nargs="+", default=["implicit", "rk4"])
    args = parser.parse_args(argv)
    scene = paper_scene()
    print("| method | integrator | steps (rejected) | evaluations | wall s | final q diff rad | max q diff rad | "
          "min exact clearance diff m |")
    print("|---|---|---|---|---|---|---|---|")
    for m in args.methods:
        shield = None if m == "none" else m
        ref = run_method(scene, shield, args.duration, integrator="reference")
        print(f"| {m} | reference (Radau) | {ref['integrator_steps']} | | {ref['wall_s']:.1f} | - | - | - |")
        for scheme in args.schemes:
            run_method(scene, shield, 0.02, integrator=scheme)  # compile outside the timing
            for dt in args.sim_dts:
                try:
                    run = run_method(scene, shield, args.duration, integrator=scheme, sim_dt=dt)
                except UnsafeStepError as err:
                    print(f"| {m} | {scheme} {dt * 1e3:g} ms | failed: {err} | | | | | |")
                    continue
                c = compare(run, ref)
                print(f"| {m} | {scheme} {dt * 1e3:g} ms | {run['integrator_steps']} ({run['rejected_steps']}) | "
                      f"{run['evaluations']} | {run['wall_s']:.2f} | {c['final_q_max_abs_diff_rad']:.1e} | "
                      f"{c['q_max_abs_diff_rad']:.1e} | {c['min_exact_clearance_diff_m']:.1e} |")


if __name__ == "__main__":
    main()
