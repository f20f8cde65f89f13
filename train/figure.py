"""Success against contacts for every evaluated method: the safe-RL plot (return or success on one
axis, the constraint's cost on the other).

    python -m train.figure --results results --out docs/safe_rl.png

Reads every ``summary.json`` under ``--results`` (``train/evaluate.py``'s rows: the PD baselines and
every run on its own env, deployed with the APF shield, and so on), and plots each row's success
rate against its contact episodes (episodes with any cost, of its held-out episodes). A
configuration with several seeds (``train.report.across_seeds``) would carry its interval; every
row today is one seed, so the points carry none.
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


def rows(results: Path) -> list[dict]:
    """Every evaluation row under ``results``, once each (``pd_sweep`` left out: the base-separation sweep is
    not a method), sorted by label."""
    out = []
    for path in sorted(results.glob("*/eval*/summary.json")):
        if path.parts[-3] == "pd_sweep":
            continue
        row = json.loads(path.read_text())
        label = row["agent"] + (", deployed with APF" if path.parts[-2] == "eval_apf" else "")  # as report.py names it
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
    fig, (ax, key) = plt.subplots(1, 2, figsize=(11.0, 5.4), dpi=120, gridspec_kw={"width_ratios": (1.25, 1.0)})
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
    ax.set_title("Success against contacts: crossing task (2.5 m), one seed each", fontsize=10)
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    print(f"[figure] {out}: {len(data)} rows")
    return out


if __name__ == "__main__":
    main(tyro.cli(Args))
