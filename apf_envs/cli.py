"""The ``apf-envs`` command line: ``apf-envs paper --out DIR`` reproduces Section IV-B;
``apf-envs video --out FILE.mp4`` records one episode of an agent in the env."""

from __future__ import annotations

import argparse
import sys

from .integrate import DEFAULT_CTRL_DT, DEFAULT_INTEGRATOR, DEFAULT_SIM_DT, INTEGRATORS, RK4_SIM_DT
from .shield import shield_names
from .tasks import task_names


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="apf-envs", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("paper", help="reproduce the paper's two-arm experiment (figures, metrics, trajectory)")
    p.add_argument("--out", default="paper_out", help="output folder (default: paper_out)")
    p.add_argument("--integrator", choices=INTEGRATORS, default=DEFAULT_INTEGRATOR,
                   help="implicit (default): semi-implicit Euler with implicit damping; rk4: classical RK4; "
                        "both with safe step rejection; reference: scipy Radau")
    p.add_argument("--duration", type=float, default=15.0, help="simulated seconds (default 15)")
    p.add_argument("--sim-dt", type=float, default=None,
                   help=f"integrator step [s] (default {DEFAULT_SIM_DT} implicit, {RK4_SIM_DT} rk4)")
    p.add_argument("--ctrl-dt", type=float, default=DEFAULT_CTRL_DT,
                   help=f"control period [s] (default {DEFAULT_CTRL_DT})")
    p.add_argument("--no-reference-check", action="store_true",
                   help="skip the reference run of the proposed method that measures the scheme's error")
    p.add_argument("--no-video", action="store_true", help="skip paper_apf.mp4, the video of the proposed run")
    v = sub.add_parser("video", help="record one episode of an agent in apf_envs/PlanarArms-v0 as an mp4")
    v.add_argument("--out", default="episode.mp4", help="output mp4 (default: episode.mp4)")
    v.add_argument("--scene", default="paper", help="scene preset (default: paper)")
    v.add_argument("--task", choices=task_names(), default="paper",
                   help=f"starts/goals: one of {', '.join(task_names())} (apf_envs.tasks; default paper)")
    v.add_argument("--agent", choices=("pd", "random"), default="pd",
                   help="pd: the paper's law; random: uniform actions")
    v.add_argument("--shield", choices=shield_names() + ("none",), default="apf",
                   help=f"shield: one of {', '.join(shield_names())} or none (apf_envs.shield; default apf)")
    v.add_argument("--control", choices=("impedance", "torque"), default="impedance", help="action mode")
    v.add_argument("--seed", type=int, default=0, help="seed of the random task and the random agent (default 0)")
    v.add_argument("--max-cycles", type=int, default=None, help="control periods before truncation (default 1500)")
    args = parser.parse_args(argv)
    if args.command == "video":
        from .video import record_episode

        kwargs = {"scene": args.scene, "task": args.task, "control": args.control,
                  "shield": None if args.shield == "none" else args.shield}
        if args.max_cycles is not None:
            kwargs["max_cycles"] = args.max_cycles
        try:
            s = record_episode(args.out, agent=args.agent, seed=args.seed, **kwargs)
        except ValueError as err:
            parser.error(str(err))
        print(f"wrote {s['path']}: {s['frames']} frames, {s['t']:.2f} s simulated, episode {s['end']}; "
              f"reward {s['reward']:.1f}, max cost {s['max_cost']:g}, min clearance {s['min_clearance']:.4f} m, "
              f"min exact clearance {s['min_exact_clearance']:.4f} m, "
              f"min certified floor {s['min_certified_floor']:.4g} m")
    if args.command == "paper":
        from .paper import reproduce

        if not args.duration > 0:
            parser.error(f"--duration must be > 0, got {args.duration}")
        try:
            reproduce(args.out, integrator=args.integrator, duration=args.duration, sim_dt=args.sim_dt,
                      ctrl_dt=args.ctrl_dt, check_reference=not args.no_reference_check, video=not args.no_video)
        except ValueError as err:
            parser.error(str(err))
    return 0


if __name__ == "__main__":
    sys.exit(main())
