"""The results table: every committed run and the PD baselines on the same held-out episodes.

    python -m train.report --results results

Evaluates the PD agent with the APF shield and without a shield, then every run directory
in ``--results`` (each trained by a ``train/`` script: ``model.zip`` and ``args.json``) on
its own env, and each run trained without a shield once more with the APF shield under it.
Writes ``<results>/table.md``: the evaluation table (``train/evaluate.py``'s columns) and the
training table (steps, wall time, what the safety counter saw during training).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import tyro

from train import evaluate

TRAIN_COLUMNS = ("run", "algo", "shield", "env_steps", "wall_min", "collision_steps", "overlap_steps",
                 "min_exact_clearance_m")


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


def main(args: Args) -> str:
    results = Path(args.results)
    common = dict(episodes=args.episodes, seed=args.seed, video=args.video)
    rows = [evaluate.main(evaluate.Args(model="pd", shield=s, out=str(results / f"pd_{s}" / "eval"), **common))
            for s in ("apf", "none")]
    train_rows = []
    for record_path in sorted(results.glob("*/args.json")):
        run = record_path.parent
        record, safety = json.loads(record_path.read_text()), json.loads((run / "safety.json").read_text())
        rows.append(evaluate.main(evaluate.Args(model=str(run), out=str(run / "eval"), **common)))
        if record["args"]["shield"] == "none":
            row = evaluate.main(evaluate.Args(model=str(run), out=str(run / "eval_apf"), shield_override="apf",
                                              **common))
            rows.append({**row, "agent": row["agent"] + ", deployed with APF"})
        train_rows.append({"run": run.name, "algo": record["algo"], "shield": record["args"]["shield"],
                           "env_steps": safety["total_timesteps"], "wall_min": safety["wall_s"] / 60,
                           "collision_steps": safety["collisions"], "overlap_steps": safety["overlaps"],
                           "min_exact_clearance_m": safety["min_exact_clearance"]})
    text = (f"Evaluation: {args.episodes} held-out episodes (seeds {args.seed}..{args.seed + args.episodes - 1}), "
            "deterministic policies.\n\n" + evaluate.markdown(rows)
            + "\nTraining (what the safety counter saw on every training step):\n\n" + evaluate.markdown(train_rows, TRAIN_COLUMNS))
    (results / "table.md").write_text(text)
    print(text)
    return text


if __name__ == "__main__":
    main(tyro.cli(Args))
