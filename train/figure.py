"""Success against contacts for every evaluated method: the safe-RL plot (return or success on one
axis, the constraint's cost on the other); and every run's learning curve.

    python -m train.figure --results results --out docs/safe_rl.png --curves docs/curves.png

Reads every ``summary.json`` under ``--results`` (``train/evaluate.py``'s rows: the PD baselines and
every run on its own env, deployed with the APF shield, and so on), and plots each row's success
rate against its contact episodes (episodes with any cost, of its held-out episodes). A
configuration with several seeds (``train.report.across_seeds``) would carry its interval; every
row today is one seed, so the points carry none.

The learning curves (``--curves``): each run's training success rate (SB3's ``rollout/success_rate``,
over its last 100 episodes; RLlib's per iteration) against its env steps, from its ``progress.csv``
(a resumed run's parts joined, ``train.common.read_progress``), and where it flattened
(``flattened``), the measure by which a run's budget is chosen.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import tyro


@dataclass
class Args:
    results: str = "results"
    """directory of run and baseline directories (``train/report.py``'s)"""
    out: str = "docs/safe_rl.png"
    """the figure (PNG)"""
    curves: str | None = None
    """also draw every run's learning curve into this PNG, and print where each flattened"""

# the columns of a progress.csv that hold the env steps and the training success rate: SB3's, then RLlib's
STEP_KEYS = ("time/total_timesteps", "env_steps")
SUCCESS_KEYS = ("rollout/success_rate", "success_rate")
FLAT_TOL = 0.05  # a curve has flattened once it comes within this of its best (smoothed) level


def curve(run: Path) -> tuple[list[float], list[float]]:
    """(env steps, training success rate) of one run directory's log, rows without a success rate
    (before the first episode ends) left out."""
    from train.common import read_progress

    steps, success = [], []
    for row in read_progress(run):
        step = next((row[k] for k in STEP_KEYS if row.get(k) not in (None, "")), None)
        rate = next((row[k] for k in SUCCESS_KEYS if row.get(k) not in (None, "")), None)
        if step is not None and rate is not None:
            steps.append(float(step))
            success.append(float(rate))
    return steps, success


def flattened(steps, success, tol: float = FLAT_TOL, window: float = 0.05) -> float:
    """The first env step at which the curve, smoothed by a trailing mean over ``window`` of its
    points (at least one), comes within ``tol`` of its best smoothed level: where more budget
    stopped buying success. A curve whose best level is in its last 10 % had not flattened (more
    budget might help): its last step is returned. NaN for an empty curve."""
    n = len(success)
    if not n:
        return float("nan")
    k = max(1, int(round(window * n)))
    smooth = [sum(success[max(0, i - k + 1):i + 1]) / (i + 1 - max(0, i - k + 1)) for i in range(n)]
    best = max(smooth)
    if smooth.index(best) >= 0.9 * n and best - smooth[0] > tol:
        return float(steps[-1])
    return float(steps[next(i for i, v in enumerate(smooth) if v >= best - tol)])


def draw_curves(results: Path, out: Path) -> list[dict]:
    """Every run's learning curve into ``out`` (one panel per run, the flattening step marked);
    returns per run its name, last env step, final success level and flattening step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [p.parent for p in sorted(results.glob("*/progress.csv"))]
    data = [(run, *curve(run)) for run in runs]
    data = [d for d in data if d[1]]
    if not data:
        raise ValueError(f"no progress.csv with a success rate under {results}/*/")
    cols = 4
    rows_ = (len(data) + cols - 1) // cols
    fig, axes = plt.subplots(rows_, cols, figsize=(3.2 * cols, 2.4 * rows_), dpi=110, squeeze=False, sharey=True)
    table = []
    for ax, (run, steps, success) in zip(axes.flat, data):
        flat = flattened(steps, success)
        k = max(1, int(round(0.1 * len(success))))
        table.append({"run": run.name, "env_steps": steps[-1], "final_success": sum(success[-k:]) / k,
                      "flattened_at": flat})
        ax.plot([s / 1e6 for s in steps], success, lw=1.0)
        ax.axvline(flat / 1e6, color="tab:red", lw=0.8, ls="--")
        ax.set_title(run.name, fontsize=8)
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(data):]:
        ax.axis("off")
    fig.supxlabel("env steps [millions]; dashed: where the smoothed curve first comes within 0.05 of its best level",
                 fontsize=8)
    fig.supylabel("training success rate", fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    for r in table:
        print(f"[curves] {r['run']}: {r['env_steps']:.0f} steps, final {r['final_success']:.2f}, "
              f"flattened at {r['flattened_at']:.0f}")
    return table


def rows(results: Path) -> list[dict]:
    """Every evaluation row under ``results``, once each (``pd_sweep`` left out: the base-separation sweep is
    not a method), sorted by label."""
    out = []
    for path in sorted(results.glob("*/eval*/summary.json")):
        if path.parts[-3] == "pd_sweep":
            continue
        row = json.loads(path.read_text())
        label = row["agent"] + (", deployed with APF" if path.parts[-2] == "eval_apf" else "")  # as report.py names it
        if path.parts[-2].startswith("eval_checkpoint_"):  # an earlier checkpoint of the run
            label += f", checkpoint {path.parts[-2].removeprefix('eval_checkpoint_')}"
        out.append({"agent": label, "success": row["success_rate"],
                    "contacts": row["collision_episodes"] / row["episodes"], "shielded": row["shield"] != "none"})
    return sorted(out, key=lambda r: r["agent"])


def main(args: Args) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = rows(Path(args.results))
    if not data:
        raise ValueError(f"no summary.json under {args.results}/*/eval*/; run train/report.py first")
    fig, (ax, key) = plt.subplots(1, 2, figsize=(14.0, 6.0), dpi=120, gridspec_kw={"width_ratios": (1.0, 1.3)})
    for k, r in enumerate(data, start=1):  # numbered points, named in the key beside the axes
        style = dict(marker="o", color="tab:blue") if r["shielded"] else dict(marker="X", color="tab:orange")
        ax.scatter([r["contacts"]], [r["success"]], s=150, alpha=0.85, **style)
        ax.annotate(str(k), (r["contacts"], r["success"]), ha="center", va="center", fontsize=6.5, color="white",
                    weight="bold")
        key.text(0.0, 1.0 - k / (len(data) + 1), f"{k:>2}  {r['agent']}", fontsize=7.5, va="center",
                 color=style["color"], transform=key.transAxes)
    key.axis("off")
    key.set_title("blue: with a shield, orange: no shield", fontsize=8.5)
    ax.set_xlabel("episodes with a contact (cost > 0), fraction of the held-out episodes")
    ax.set_ylabel("success rate")
    ax.set_xlim(-0.06, 1.06)
    ax.set_ylim(-0.06, 1.06)
    ax.grid(alpha=0.3)
    ax.set_title("Success against contacts: crossing task (2.5 m), one point per run", fontsize=10)
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    print(f"[figure] {out}: {len(data)} rows")
    if args.curves is not None:
        draw_curves(Path(args.results), Path(args.curves))
    return out


if __name__ == "__main__":
    main(tyro.cli(Args))
