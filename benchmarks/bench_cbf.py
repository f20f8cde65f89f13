"""CBF-QP solve times (a benchmark, not a test): run ``python benchmarks/bench_cbf.py``.

Runs the closed loop of ``tests/test_cbf.py`` (paper scene with torque limits, 2 arms x 4 links,
44 guarded pairs and 16 joint-limit barriers; a stiff PD toward crossing targets, held over
10 ms periods) with the default filter, keeps every QP the filter actually had to solve (the
clipped reference broke a row), and times each solver of ``apf_envs.cbf.SOLVERS`` on the same
QPs: the solver call alone (``CBFQP._solve``: the dense QP assembled and solved), the median
and the 95th percentile over the QPs of the best of ``--repeat`` calls each. Also the whole
``filter`` call (barriers, curvature, M, rows, selection, QP) per state, and whether the
solvers agree (largest |u| difference from the default's answer).
"""

from __future__ import annotations

import argparse
import math
import platform
import time

import numpy as np

from apf_envs.cbf import CBFQP, SOLVERS, rollout
from apf_envs.dynamics import gravity
from apf_envs.scene import paper_scene

KP = np.array([60.0, 30, 15, 5, 60, 30, 15, 5])
KD = np.array([10.0, 5, 2, 0.5, 10, 5, 2, 0.5])
Q_TARGET = np.array([0.6, -0.9, -0.6, 0.0, 2.5, 0.9, 0.6, 0.0])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3.0)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args(argv)
    scene = paper_scene(limits=True)

    def reference(q, dq, t):
        g = np.concatenate([gravity(a, qi, scene.gravity) for a, qi in zip(scene.arms, scene.split(q))])
        return g - KP * (q - Q_TARGET) - KD * dq

    cbf = CBFQP(scene)
    qps = []
    solve = cbf._solve

    def recording(N, b, u_ref):
        qps.append((N.copy(), b.copy(), u_ref.copy()))
        return solve(N, b, u_ref)

    cbf._solve = recording
    t0 = time.perf_counter()
    run = rollout(scene, reference, np.concatenate(scene.initial), duration=args.duration, sim_dt=0.001, cbf=cbf)
    del cbf._solve
    states = list(zip(run.q[:-1:10], run.dq[:-1:10]))  # 10 substeps a period: the period starts
    t_filter = []
    for q, dq in states:
        u_ref = reference(q, dq, 0.0)
        t1 = time.perf_counter()
        cbf.filter(q, dq, u_ref)
        t_filter.append(time.perf_counter() - t1)
    print(f"{platform.processor() or platform.machine()}, Python {platform.python_version()}; "
          f"{len(run.info)} periods, {len(qps)} QPs solved (rows per QP: median "
          f"{int(np.median([len(b) for _, b, _ in qps]))}, max {max(len(b) for _, b, _ in qps)}), "
          f"slack at {sum(i.status == 'slack' for i in run.info)}; run {time.perf_counter() - t0:.1f} s")
    print(f"filter() per state: median {1e6 * np.median(t_filter):.0f} us, "
          f"p95 {1e6 * np.percentile(t_filter, 95):.0f} us")
    answers = {}
    for solver in SOLVERS:
        f = CBFQP(scene, solver=solver)
        times, us = [], []
        for N, b, u_ref in qps:
            best = math.inf
            for _ in range(args.repeat):
                t1 = time.perf_counter()
                u, _, flag = f._solve(N, b, u_ref)
                best = min(best, time.perf_counter() - t1)
            times.append(best)
            us.append(u if flag == "ok" else np.full(scene.nq, np.nan))
        answers[solver] = np.array(us)
        diff = np.nanmax(np.abs(answers[solver] - answers[SOLVERS[0]]))
        print(f"{solver:10s} per QP: median {1e6 * np.median(times):7.0f} us, p95 {1e6 * np.percentile(times, 95):7.0f}"
              f" us; failures {int(np.isnan(answers[solver][:, 0]).sum())}; max |u - u_{SOLVERS[0]}| {diff:.2g} N m")


if __name__ == "__main__":
    main()
