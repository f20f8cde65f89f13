"""The paper's Section IV-B experiment: two 4-DOF arms and a wall, three shields.

``run_method`` simulates the paper scene under the PD law with one shield and records
everything at the control rate; ``metrics`` turns a record into the table the README
shows; ``write_outputs`` writes fig3.png, fig4.png, metrics.json and trajectory.npz.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from .integrate import DEFAULT_CTRL_DT, DEFAULT_INTEGRATOR, Simulator
from .pd import PDAgent
from .scene import Scene, paper_scene
from .safety import certified_floor, pair_distance
from .shield import APFShield

METHODS = ("apf", "spheres", "none")
METHOD_LABELS = {"apf": "proposed (eq. 10)", "spheres": "sphere cover", "none": "no shield"}
THRESHOLDS = (0.05, 0.1)


def run_method(
    scene: Scene,
    shield: str | None,
    duration: float = 15.0,
    integrator: str = DEFAULT_INTEGRATOR,
    ctrl_dt: float = DEFAULT_CTRL_DT,
    sim_dt: float | None = None,
    progress=None,
) -> dict:
    """Simulate ``scene`` under the PD agent (impedance mode) with ``shield`` for ``duration`` s.

    Returns arrays sampled at every control instant (t = 0, ctrl_dt, ...): ``t`` (T,),
    ``q``, ``dq``, ``tau`` (total applied torque), ``g`` (its gravity part), ``tau_shield``
    (T, nq); ``gap`` (T, P): D - r of eq. (10) for every body pair of the scene (an audit for
    every method, whatever shield acts); ``exact`` (T, P_audit): the exact signed rectangle
    distance of every pair that can meet (``Scene.audit_pairs``: the same pairs first, then
    each first link with its mount); ``lyapunov``, ``supplied`` (T,); ``active`` (T,) shield
    terms inside their range; ``guarded_gap``, ``guarded_r`` (T, P_shield): D - r and r of
    the acting shield's own pairs; and the run's scalars (wall time, integrator steps,
    shield evaluations).
    """
    sim = Simulator(scene, shield=shield, control="impedance", ctrl_dt=ctrl_dt, sim_dt=sim_dt,
                    integrator=integrator)
    agent = PDAgent(scene, mode="impedance")
    audit = APFShield(scene)
    audit_pairs, trim = scene.audit_pairs()
    sizes = scene.body_sizes()
    n_steps = int(round(duration / ctrl_dt))
    sim.reset()
    rec = {k: [] for k in ("t", "q", "dq", "tau", "g", "tau_shield", "gap", "exact", "lyapunov", "supplied",
                            "active", "guarded_gap", "guarded_r")}
    steps = rejected = 0
    min_guarded_gap = math.inf

    def record(action):
        q, dq = sim.q, sim.dq
        tq = sim.torques(action)
        kins = sim.current_terms.kins
        exact = pair_distance(*audit.body_poses(kins), sizes, audit_pairs, trim, shapes=scene.body_shapes())
        rec["t"].append(sim.t)
        rec["q"].append(q)
        rec["dq"].append(dq)
        rec["tau"].append(tq["total"])
        rec["g"].append(tq["gravity"])
        rec["tau_shield"].append(tq["shield"])
        rec["gap"].append(audit.clearance(kins)[0])
        rec["exact"].append(exact)
        rec["lyapunov"].append(sim.lyapunov(action))
        rec["supplied"].append(sim.supplied)
        sh = sim.current_terms.shield
        rec["active"].append(sh.active if sh is not None else 0)
        rec["guarded_gap"].append(sh.gap if sh is not None else np.zeros(0))
        rec["guarded_r"].append(sh.r if sh is not None else np.zeros(0))

    start = time.perf_counter()
    action = agent.act(sim.q, sim.dq)
    record(action)
    for _ in range(n_steps):
        action = agent.act(sim.q, sim.dq)
        info = sim.step(action)
        steps += info.steps
        rejected += info.rejected
        min_guarded_gap = min(min_guarded_gap, info.min_gap)
        record(action)
        if progress is not None:
            progress.update(1)
    wall = time.perf_counter() - start
    out = {k: np.asarray(v) for k, v in rec.items()}
    out.update(
        shield=shield or "none",
        integrator=integrator,
        ctrl_dt=ctrl_dt,
        sim_dt=sim.sim_dt,
        wall_s=wall,
        integrator_steps=steps,
        rejected_steps=rejected,
        min_guarded_gap=min_guarded_gap,
        n_guarded_pairs=sim.shield.n_pairs if sim.shield is not None else 0,
        shield_evaluations=sim.shield_evaluations,
        evaluations=sim.evaluations,
    )
    return out


def _settling_time(t, err, threshold):
    """First time after which ||e|| stays below ``threshold`` to the end of the run (None: never)."""
    above = np.flatnonzero(err >= threshold)
    if len(above) == 0:
        return float(t[0])
    if above[-1] == len(t) - 1:
        return None
    return float(t[above[-1] + 1])


def _integral(t, y):
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)))


def metrics(scene: Scene, run: dict) -> dict:
    """Per-arm and per-run figures of one ``run_method`` record (keys: ``docs/reproduction.md``)."""
    t = run["t"]
    goal = scene.flat(scene.goals, "goals")
    names = scene.body_names()
    pairs = scene.pairs()
    audit_pairs, _ = scene.audit_pairs()
    owner = np.concatenate([scene.link_owner(), np.full(len(scene.obstacles), -1)])
    L0 = run["lyapunov"][0]
    balance = run["lyapunov"] - L0 - run["supplied"]
    certificate = None
    if run["guarded_gap"].size:
        # PD with a fixed target: L(t) <= L(0), so every V <= L(0) (DESIGN.md 3).
        floor = certified_floor(run["guarded_r"], scene.rho, L0)
        certificate = {"V_bar": float(L0), "min_floor_m": float(floor.min()),
                       "min_margin_m": float(np.min(run["guarded_gap"] - floor)),
                       "holds": bool(np.all(run["guarded_gap"] >= floor))}
    per_arm = []
    for i, s in enumerate(scene.arm_slices):
        err = np.linalg.norm(run["q"][:, s] - goal[s], axis=1)
        tau = np.linalg.norm(run["tau"][:, s], axis=1)
        tau_ng = np.linalg.norm(run["tau"][:, s] - run["g"][:, s], axis=1)
        mine = (owner[pairs[:, 0]] == i) | (owner[pairs[:, 1]] == i)
        mine_audit = (owner[audit_pairs[:, 0]] == i) | (owner[audit_pairs[:, 1]] == i)
        gap, exact = run["gap"][:, mine], run["exact"][:, mine_audit]
        kg = np.unravel_index(np.argmin(gap), gap.shape)
        ke = np.unravel_index(np.argmin(exact), exact.shape)
        pg, pe = pairs[mine][kg[1]], audit_pairs[mine_audit][ke[1]]
        per_arm.append({
            "arm": f"arm_{i}",
            **{f"time_to_err_{th}": _settling_time(t, err, th) for th in THRESHOLDS},
            "final_err": float(err[-1]),
            "peak_tau": float(tau.max()),
            "int_tau": _integral(t, tau),
            "int_tau_minus_g": _integral(t, tau_ng),
            "min_gap": float(gap[kg]),
            "min_gap_pair": f"{names[pg[0]]} / {names[pg[1]]}",
            "min_gap_t": float(t[kg[0]]),
            "min_exact": float(exact[ke]),
            "min_exact_pair": f"{names[pe[0]]} / {names[pe[1]]}",
            "min_exact_t": float(t[ke[0]]),
        })
    return {
        "method": run["shield"],
        "label": METHOD_LABELS.get(run["shield"], run["shield"]),
        "arms": per_arm,
        "guarded_pairs": int(run["n_guarded_pairs"]),
        "shield_evaluations": int(run["shield_evaluations"]),
        "shield_terms_evaluated": int(run["n_guarded_pairs"] * run["shield_evaluations"]),
        "mean_active_terms": float(np.mean(run["active"])),
        "overlap": bool(np.min(run["exact"]) < 0),
        "min_guarded_gap_any_step": float(run["min_guarded_gap"]),
        "certificate": certificate,
        "lyapunov_balance_error": float(np.max(np.abs(balance)) / max(abs(L0), 1e-12)),
        "integrator": run["integrator"],
        "sim_dt": run["sim_dt"],
        "ctrl_dt": run["ctrl_dt"],
        "integrator_steps": int(run["integrator_steps"]),
        "rejected_steps": int(run["rejected_steps"]),
        "wall_s": float(run["wall_s"]),
    }


def compare(run: dict, ref: dict) -> dict:
    """How far a run is from the reference run of the same method."""
    return {
        "final_q_max_abs_diff_rad": float(np.max(np.abs(run["q"][-1] - ref["q"][-1]))),
        "q_max_abs_diff_rad": float(np.max(np.abs(run["q"] - ref["q"]))),
        "min_exact_clearance_diff_m": float(abs(np.min(run["exact"]) - np.min(ref["exact"]))),
        "min_gap_diff_m": float(abs(np.min(run["gap"]) - np.min(ref["gap"]))),
    }


def _fmt(v, digits=3):
    if v is None:
        return "never"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def table(all_metrics: list[dict]) -> str:
    """The metrics as a Markdown table, one row per method and arm."""
    head = ("method", "arm", "t(e<0.05) s", "t(e<0.1) s", "final e rad", "peak |tau| Nm", "int|tau| Nms",
            "int|tau-g| Nms", "min D-r m (pair, t)", "min exact m (pair, t)")
    rows = []
    for m in all_metrics:
        for a in m["arms"]:
            rows.append((
                m["label"], a["arm"], _fmt(a["time_to_err_0.05"], 2), _fmt(a["time_to_err_0.1"], 2),
                _fmt(a["final_err"], 4), _fmt(a["peak_tau"], 1), _fmt(a["int_tau"], 1),
                _fmt(a["int_tau_minus_g"], 1),
                f"{a['min_gap']:.4f} ({a['min_gap_pair']}, {a['min_gap_t']:.2f})",
                f"{a['min_exact']:.4f} ({a['min_exact_pair']}, {a['min_exact_t']:.2f})",
            ))
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    lines.append("")
    head2 = ("method", "guarded pairs", "shield terms evaluated", "mean active terms", "overlap",
             "certified floor m (min margin)", "Lyapunov balance error", "integrator", "steps (rejected)",
             "wall s")
    lines += ["| " + " | ".join(head2) + " |", "|" + "---|" * len(head2)]
    for m in all_metrics:
        lines.append("| " + " | ".join((
            m["label"], str(m["guarded_pairs"]), str(m["shield_terms_evaluated"]), f"{m['mean_active_terms']:.2f}",
            "yes" if m["overlap"] else "no",
            "-" if m["certificate"] is None
            else f"{m['certificate']['min_floor_m']:.2e} ({m['certificate']['min_margin_m']:.3f})",
            f"{m['lyapunov_balance_error']:.2e}",
            f"{m['integrator']} (sim_dt {m['sim_dt']:g} s)" if m["integrator"] != "reference" else "reference (Radau)",
            f"{m['integrator_steps']} ({m['rejected_steps']})", f"{m['wall_s']:.1f}",
        )) + " |")
    return "\n".join(lines)


ARM_COLORS = ("#1f5fbf", "#2e9e44", "#c77c02", "#8e44ad", "#16a085", "#7f8c8d")


def _draw_scene(ax, scene: Scene, q, alpha=1.0, goal=False):
    """Draw every arm's links at flat configuration ``q`` (goal=True: red outlines)."""
    from matplotlib.patches import Polygon

    from .dynamics import forward_kinematics
    from .shapes import outline_at

    for i, (arm, qi) in enumerate(zip(scene.arms, scene.split(q))):
        kin = forward_kinematics(arm, qi)
        for c in (outline_at(*body) for body in zip(arm.link_shapes, kin.centers, kin.angles, arm.lengths,
                                                          arm.widths)):
            if goal:
                ax.add_patch(Polygon(c, closed=True, fill=False, edgecolor="red", lw=0.8, alpha=0.9, zorder=5))
            else:
                ax.add_patch(Polygon(c, closed=True, facecolor=ARM_COLORS[i % len(ARM_COLORS)], edgecolor="k",
                                     lw=0.3, alpha=alpha, zorder=3))


def _draw_static(ax, scene: Scene):
    from matplotlib.patches import Circle, Polygon

    from .shapes import outline_at

    for o, color in [(o, "0.35") for o in scene.obstacles] + [(d, "0.75") for d in scene.decorations]:
        if o.shape == "circle":  # matplotlib's own disc (exact at any zoom); every other shape its outline
            ax.add_patch(Circle(o.center, o.radius, facecolor=color, edgecolor="none", zorder=2))
            continue
        c = outline_at(o.shape, o.center, o.angle, o.length, o.width)
        ax.add_patch(Polygon(c, closed=True, facecolor=color, edgecolor="none", zorder=2))


def figure3(scene: Scene, runs: dict, path, panels: int = 5, every: float = 0.5):
    """The paper's Fig. 3: one row per method, ``panels`` time windows, a snapshot every
    ``every`` seconds (later snapshots more opaque), desired configurations outlined in red."""
    plt = _pyplot()
    methods = list(runs)
    goal = scene.flat(scene.goals, "goals")
    reach = max(sum(a.lengths) for a in scene.arms)
    xs = [a.base[0] for a in scene.arms]
    xlim = (min(xs) - reach, max(xs) + reach)
    ylim = (-0.2, max(a.base[1] for a in scene.arms) + reach)
    width = 3.2
    height = width * (ylim[1] - ylim[0]) / (xlim[1] - xlim[0]) + 0.35
    fig, axes = plt.subplots(len(methods), panels, figsize=(width * panels, height * len(methods) + 0.5),
                             squeeze=False)
    for row, m in enumerate(methods):
        run = runs[m]
        t = run["t"]
        window = t[-1] / panels
        for col in range(panels):
            ax = axes[row, col]
            _draw_static(ax, scene)
            t0, t1 = col * window, (col + 1) * window
            shots = np.arange(t0, t1 + 1e-9, every)
            for k, ts in enumerate(shots):
                idx = int(np.argmin(np.abs(t - ts)))
                _draw_scene(ax, scene, run["q"][idx], alpha=0.15 + 0.75 * (k + 1) / len(shots))
            _draw_scene(ax, scene, goal, goal=True)
            ax.set_xlim(*xlim)
            ax.set_ylim(*ylim)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            letter = "abcdefghijklmnopqrstuvwxyz"[row * panels + col]
            ax.set_title(f"({letter}) {t0:.0f}-{t1:.0f} s", fontsize=9)
            if col == 0:
                ax.set_ylabel(METHOD_LABELS.get(m, m), fontsize=9)
    fig.suptitle("Two 4-DOF planar arms and a wall: snapshots every 0.5 s, desired configurations in red")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figure4(scene: Scene, runs: dict, path):
    """The paper's Fig. 4: ||q_i - q_i^d|| and ||tau_i|| against time, every method and arm."""
    plt = _pyplot()
    n = len(scene.arms)
    fig, axes = plt.subplots(2, n, figsize=(5.5 * n, 6), squeeze=False, sharex=True)
    goal = scene.flat(scene.goals, "goals")
    styles = {"apf": "-", "spheres": "--", "none": ":"}
    for m, run in runs.items():
        for i, s in enumerate(scene.arm_slices):
            kw = dict(ls=styles.get(m, "-"), label=METHOD_LABELS.get(m, m), lw=1.4)
            axes[0, i].plot(run["t"], np.linalg.norm(run["q"][:, s] - goal[s], axis=1), **kw)
            axes[1, i].plot(run["t"], np.linalg.norm(run["tau"][:, s], axis=1), **kw)
    for i in range(n):
        axes[0, i].set_title(f"robot {i + 1}")
        axes[0, i].set_ylabel(r"$\|q_i - q_i^d\|$ [rad]")
        axes[1, i].set_ylabel(r"$\|\tau_i\|$ [N m]")
        axes[1, i].set_xlabel("t [s]")
        for ax in axes[:, i]:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _pyplot():
    from ._optional import require

    mpl = require("matplotlib", "plot", "drawing the paper's figures")
    mpl.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_trajectory(scene: Scene, runs: dict, path):
    """trajectory.npz: ``t`` and ``{method}/arm_{i}/{q,dq,tau}`` for every method and arm."""
    arrays = {"t": next(iter(runs.values()))["t"]}
    for m, run in runs.items():
        for i, s in enumerate(scene.arm_slices):
            for key in ("q", "dq", "tau"):
                arrays[f"{m}/arm_{i}/{key}"] = run[key][:, s]
    np.savez_compressed(path, **arrays)


def reproduce(out_dir, integrator: str = DEFAULT_INTEGRATOR, duration: float = 15.0, sim_dt: float | None = None,
              ctrl_dt: float = DEFAULT_CTRL_DT, check_reference: bool = True, methods=METHODS, echo=print,
              video: bool = True) -> dict:
    """Run every method, write fig3.png, fig4.png, metrics.json and trajectory.npz into ``out_dir``,
    and (``video``, with the proposed method) paper_apf.mp4, the proposed run at 1 / ctrl_dt fps.

    With a compiled scheme and ``check_reference``, the proposed method is also run with the
    reference integrator and their disagreement is reported (``metrics.json["reference_check"]``).
    """
    from ._optional import require

    tqdm = require("tqdm", "plot", "the progress bar of `apf-envs paper`").tqdm
    if video:  # fail now, not after the runs
        require("pygame", "render", "the video of `apf-envs paper`")
        require("imageio_ffmpeg", "render", "the video of `apf-envs paper`")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scene = paper_scene()
    n = int(round(duration / ctrl_dt))
    jobs = [(m, integrator) for m in methods]
    if integrator != "reference" and check_reference and "apf" in methods:
        jobs.append(("apf", "reference"))
    runs, refs = {}, {}
    with tqdm(total=n * len(jobs), unit="ctrl step", desc="paper scene", smoothing=0.05) as bar:
        for m, integ in jobs:
            bar.set_postfix_str(f"{METHOD_LABELS[m]}, {integ}")
            run = run_method(scene, None if m == "none" else m, duration, integ, ctrl_dt, sim_dt, bar)
            (refs if integ != integrator else runs)[m] = run
    all_metrics = [metrics(scene, runs[m]) for m in methods]
    report = {"scene": "paper", "duration_s": duration, "methods": all_metrics}
    if refs:
        report["reference_check"] = {m: {**compare(runs[m], refs[m]), "reference_wall_s": refs[m]["wall_s"]}
                                     for m in refs}
    report["sphere_radii"] = _sphere_radii_report(scene)
    (out / "metrics.json").write_text(json.dumps(report, indent=2))
    save_trajectory(scene, runs, out / "trajectory.npz")
    figure3(scene, runs, out / "fig3.png")
    figure4(scene, runs, out / "fig4.png")
    written = [out / "fig3.png", out / "fig4.png", out / "metrics.json", out / "trajectory.npz"]
    if video and "apf" in runs:
        written.append(write_run_video(scene, runs["apf"], out / "paper_apf.mp4"))
    echo(table(all_metrics))
    for m, c in report.get("reference_check", {}).items():
        echo(f"\n{integrator} vs reference ({METHOD_LABELS[m]}): "
             f"final q differs by {c['final_q_max_abs_diff_rad']:.2e} rad "
             f"(max over the run {c['q_max_abs_diff_rad']:.2e}), minimum exact clearance by "
             f"{c['min_exact_clearance_diff_m']:.2e} m; the reference took {c['reference_wall_s']:.1f} s")
    echo("\nwrote " + ", ".join(str(p) for p in written))
    return report


def write_run_video(scene: Scene, run: dict, path) -> Path:
    """An mp4 of one ``run_method`` record: every control instant, the goals outlined in red,
    the nearest pair's eq. (10) envelope and its clearance (D - r and exact) overlaid."""
    from .render import nearest_overlay, render_trajectory

    goal = scene.flat(scene.goals, "goals")
    P = len(scene.pairs())  # the audit's first P pairs are scene.pairs(), which the overlay draws
    overlays = [nearest_overlay(scene, q, gap, exact[:P]) for q, gap, exact in zip(run["q"], run["gap"], run["exact"])]
    label = METHOD_LABELS.get(run["shield"], run["shield"])
    captions = [f"{label}   t = {t:.2f} s" for t in run["t"]]
    render_trajectory(scene, run["q"], path, fps=1.0 / run["ctrl_dt"], goals=goal, captions=captions,
                      overlays=overlays)
    return Path(path)


def _sphere_radii_report(scene: Scene) -> list:
    """Table I's sphere radii next to the covering radii we use (DESIGN.md 2b)."""
    from .scene import PAPER_SPHERE_RADII
    from .shield import sphere_cover

    rows = []
    for i, arm in enumerate(scene.arms):
        for j, (l, w, n) in enumerate(zip(arm.lengths, arm.widths, arm.spheres)):
            rows.append({"arm": i, "link": j, "spheres": n, "paper_radius": PAPER_SPHERE_RADII[i][j],
                         "covering_radius": round(sphere_cover(l, w, n)[1], 6)})
    return rows
