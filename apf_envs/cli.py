"""The ``apf-envs`` command line: ``apf-envs paper --out DIR`` reproduces Section IV-B."""

from __future__ import annotations

import argparse
import sys

from .integrate import DEFAULT_CTRL_DT, DEFAULT_SIM_DT


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="apf-envs", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("paper", help="reproduce the paper's two-arm experiment (figures, metrics, trajectory)")
    p.add_argument("--out", default="paper_out", help="output folder (default: paper_out)")
    p.add_argument("--integrator", choices=("fast", "reference"), default="fast",
                   help="fast: RK4 at --sim-dt with safe step rejection (default); reference: scipy Radau")
    p.add_argument("--duration", type=float, default=15.0, help="simulated seconds (default 15)")
    p.add_argument("--sim-dt", type=float, default=DEFAULT_SIM_DT,
                   help=f"integrator step of the fast scheme [s] (default {DEFAULT_SIM_DT})")
    p.add_argument("--ctrl-dt", type=float, default=DEFAULT_CTRL_DT, help=f"control period [s] (default {DEFAULT_CTRL_DT})")
    p.add_argument("--no-reference-check", action="store_true",
                   help="skip the reference run of the proposed method that measures the fast scheme's error")
    args = parser.parse_args(argv)
    if args.command == "paper":
        from .paper import reproduce

        if not args.duration > 0:
            parser.error(f"--duration must be > 0, got {args.duration}")
        try:
            reproduce(args.out, integrator=args.integrator, duration=args.duration, sim_dt=args.sim_dt,
                      ctrl_dt=args.ctrl_dt, check_reference=not args.no_reference_check)
        except ValueError as err:
            parser.error(str(err))
    return 0


if __name__ == "__main__":
    sys.exit(main())
