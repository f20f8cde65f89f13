"""The results table: every committed run and the PD baselines on the same held-out episodes.

    python -m train.report --results results

First the PD law alone on the task at several base separations, with and without the APF
shield (``pd_sweep/``; at the training task's separation, ``pd_apf/`` and ``pd_none/``), and at
that separation with torque and joint limits under each shield (``pd_<shield>_limits/``). Then
every run directory in ``--results`` (each trained by a ``train/`` script: ``model.zip`` and
``args.json``) on its own env, and each run trained without a shield once more with the APF
shield under it.
Writes ``<results>/table.md``: the PD sweep, the evaluation table (``train/evaluate.py``'s
columns) and the training table (steps, wall time, what the safety counter saw in training).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import tyro

from train import evaluate
from train.common import TaskArgs

SWEEP_COLUMNS = ("base_separation_m", "shield", "episodes", "success_rate", "mean_time_to_goal_s",
                 "collision_episodes", "min_exact_clearance_m")
TRAIN_COLUMNS = ("run", "algo", "shield", "env_steps", "wall_min", "collision_steps", "overlap_steps",
                 "min_exact_clearance_m", "limits")


@dataclass
class Args:
    results: str = "results"
    """directory of run directories; the PD baselines go to pd_apf/ and pd_none/ inside it"""
    episodes: int = 100
    """held-out episodes per row"""
    seed: int = 10_000
    """episode k of every row is reset with seed + k"""
    video: bool = True
    """write each row's video.mp4 (episode 0)"""
    separations: tuple[float, ...] = (2.25, 2.5, 2.75, 3.0)
    """base separations [m] of the PD sweep; the training task's (2.5) gives the table's PD rows"""
    reuse: bool = False
    """take a row from its out folder's summary.json when that holds the same model, seed and episode count,
    instead of re-running it (evaluation is deterministic: tests/test_train.py reruns the committed rows); a
    new run then costs only its own rows"""


def _evaluate(reuse: bool, eval_args: evaluate.Args) -> dict:
    """``evaluate.main(eval_args)``, or with ``reuse`` the row already in ``eval_args.out``."""
    summary_path = Path(eval_args.out) / "summary.json"
    if reuse and summary_path.is_file():
        row = json.loads(summary_path.read_text())
        if (row.get("model"), row.get("seed"), row.get("episodes")) == (eval_args.model, eval_args.seed,
                                                                       eval_args.episodes):
            print(f"[report] reusing {summary_path}")
            return row
    return evaluate.main(eval_args)


def main(args: Args) -> str:
    results = Path(args.results)
    common = dict(episodes=args.episodes, seed=args.seed, video=args.video)
    task_separation = TaskArgs().base_separation
    sweep, rows = [], []
    for sep in args.separations:
        for shield in ("apf", "none"):
            here = sep == task_separation  # the baseline rows of the main table, with videos
            out = results / f"pd_{shield}" / "eval" if here else results / "pd_sweep" / f"sep{sep:g}_{shield}"
            row = _evaluate(args.reuse, evaluate.Args(model="pd", shield=shield, base_separation=sep,
                                                      out=str(out), **{**common, "video": args.video and here}))
            sweep.append({**row, "base_separation_m": sep})
            if here:
                rows.append(row)
    for shield in ("apf", "spheres", "none"):  # the PD law on the arm with torque and joint limits
        rows.append(_evaluate(args.reuse, evaluate.Args(model="pd", shield=shield, limits=True,
                                                        out=str(results / f"pd_{shield}_limits" / "eval"),
                                                        **common)))
    train_rows = []
    for record_path in sorted(results.glob("*/args.json")):
        run = record_path.parent
        record, safety = json.loads(record_path.read_text()), json.loads((run / "safety.json").read_text())
        rows.append(_evaluate(args.reuse, evaluate.Args(model=str(run), out=str(run / "eval"), **common)))
        if record["args"]["shield"] == "none":
            row = _evaluate(args.reuse, evaluate.Args(model=str(run), out=str(run / "eval_apf"),
                                                      shield_override="apf", **common))
            rows.append({**row, "agent": row["agent"] + ", deployed with APF"})
        train_rows.append({"run": run.name, "algo": record["algo"], "shield": record["args"]["shield"],
                           "limits": bool(record["args"].get("limits", False)),
                           "env_steps": safety["total_timesteps"], "wall_min": safety["wall_s"] / 60,
                           "collision_steps": safety["collisions"], "overlap_steps": safety["overlaps"],
                           "min_exact_clearance_m": safety["min_exact_clearance"]})
    text = (f"Evaluation: {args.episodes} held-out episodes (seeds {args.seed}..{args.seed + args.episodes - 1}), "
            "deterministic policies.\n\nThe PD law alone across base separations:\n\n"
            + evaluate.markdown(sweep, SWEEP_COLUMNS) + f"\nOn the training task ({task_separation:g} m):\n\n"
            + evaluate.markdown(rows) + "\nTraining (what the safety counter saw on every training step):\n\n"
            + evaluate.markdown(train_rows, TRAIN_COLUMNS))
    (results / "table.md").write_text(text)
    print(text)
    return text


if __name__ == "__main__":
    main(tyro.cli(Args))
