"""The results table: every committed run and the PD baselines on the same held-out episodes.

    python -m train.report --results results
    python -m train.report --results results --append results/rllib_apf   # add one run's rows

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
from dataclasses import dataclass, fields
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
    append: tuple[str, ...] = ()
    """run directories to evaluate and add at the end of the existing table.md's evaluation and training tables,
    leaving its other rows as they are (nothing else is rerun)"""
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


def run_rows(run: Path, common: dict, reuse: bool = False) -> tuple[list[dict], dict]:
    """(evaluation rows, training row) of one run directory: the run on its own env (and, trained
    without a shield, once more with the APF shield under it; trained under the one-brake governor,
    once more under the split-travel one), and what its safety.json counted.
    A BenchMARL run (``train/benchmarl.py``) has its training row only: ``train.evaluate`` cannot
    load its policy."""
    record, safety = json.loads((run / "args.json").read_text()), json.loads((run / "safety.json").read_text())
    evaluated = not record["algo"].startswith("benchmarl")  # train.evaluate cannot load a BenchMARL policy
    rows = [_evaluate(reuse, evaluate.Args(model=str(run), out=str(run / "eval"), **common))] if evaluated else []
    if evaluated and record["args"]["shield"] == "none":
        row = _evaluate(reuse, evaluate.Args(model=str(run), out=str(run / "eval_apf"), shield_override="apf",
                                             **common))
        rows.append({**row, "agent": row["agent"] + ", deployed with APF"})
    if evaluated and record["args"].get("governor") == "braking":  # and deployed under the split-travel governor
        rows.append(_evaluate(reuse, evaluate.Args(model=str(run), out=str(run / "eval_split"),
                                                   governor_override="braking_split", **common)))
    if evaluated and record["args"].get("domain_randomization"):  # a randomized-trained run: its nominal-trained
        # peer on the same held-out randomized worlds
        peer = nominal_peer(run, record)
        if peer is not None:
            rows.append(_evaluate(reuse, evaluate.Args(model=str(peer), out=str(peer / "eval_randomized"),
                                                       domain_randomization=True, **common)))
    train_row = {"run": run.name, "algo": record["algo"], "shield": record["args"]["shield"],
                 "limits": bool(record["args"].get("limits", False)),
                 "env_steps": safety["total_timesteps"] if "total_timesteps" in safety else safety["frames"],
                 "wall_min": safety["wall_s"] / 60,
                 "collision_steps": safety["collisions"], "overlap_steps": safety["overlaps"],
                 "min_exact_clearance_m": safety["min_exact_clearance"]}
    return rows, train_row


TRAIN_HEADING = "\nTraining (what the safety counter saw on every training step):\n"
SEEDS_HEADING = ("\nAcross seeds (runs that differ only in their seed): the interquartile mean and the mean over "
                 "seeds, each with its 95 % stratified bootstrap interval (rliable's method, ``train/stats.py``):\n")
# what may differ between the seeds of one configuration
NOT_CONFIG = ("seed", "run_dir", "resume", "progress_bar", "tensorboard", "torch_threads", "checkpoint_every",
              "snapshot_every")
SEED_COLUMNS = ("agent", "seeds", "success_iqm", "success_mean", "collision_episodes_mean",
                "training_collision_steps_mean")


# the env's options (TaskArgs) at their defaults: a run recorded before an option existed ran at its default
TASK_DEFAULTS = {f.name: f.default for f in fields(TaskArgs)}


def config(record: dict, ignore: tuple[str, ...] = ()) -> str:
    """What makes two runs one configuration: the algo and every argument but ``NOT_CONFIG``'s and
    ``ignore``'s (a canonical JSON string); an argument at None, or an env option (``TaskArgs``) at its
    default, is as one a run recorded before it existed."""
    args = {k: v for k, v in record["args"].items() if k not in NOT_CONFIG + ignore and v is not None
            and not (k in TASK_DEFAULTS and v == TASK_DEFAULTS[k])}
    return json.dumps([record["algo"], args], sort_keys=True)


def nominal_peer(run: Path, record: dict) -> Path | None:
    """The run beside ``run`` (a randomized-trained one) trained like it in the nominal world: the
    same configuration but for ``domain_randomization``, and the same seed; None when there is none."""
    key = config(record, ("domain_randomization",))
    for path in sorted(run.parent.glob("*/args.json")):
        other = json.loads(path.read_text())
        if (not other["args"].get("domain_randomization") and other["args"]["seed"] == record["args"]["seed"]
                and config(other, ("domain_randomization",)) == key):
            return path.parent
    return None


def across_seeds(runs: list[tuple[dict, list[dict], dict]]) -> list[dict]:
    """The rows of the seeds table: ``runs`` holds (the run's ``args.json`` record, its evaluation rows,
    its training row) per run; runs whose algo and arguments agree but for ``NOT_CONFIG`` are one
    configuration, and each of its evaluation rows (on its own env, deployed with APF, ...) becomes a
    row over its seeds (only configurations with at least 2)."""
    from train import stats

    groups: dict[str, list] = {}
    for record, eval_rows, train_row in runs:
        groups.setdefault(config(record), []).append((record, eval_rows, train_row))
    out = []
    for members in groups.values():
        if len(members) < 2 or len({len(m[1]) for m in members}) != 1:
            continue
        seeds = [m[0]["args"]["seed"] for m in members]
        training = stats.summary([m[2]["collision_steps"] for m in members])
        for k in range(len(members[0][1])):
            rows = [m[1][k] for m in members]
            success = stats.summary([r["success_rate"] for r in rows])
            contacts = stats.summary([r["collision_episodes"] for r in rows])
            label = rows[0]["agent"].replace(f"seed {seeds[0]}", f"seeds {', '.join(map(str, sorted(seeds)))}")
            out.append({"agent": label, "seeds": len(members),
                        "success_iqm": stats.fmt(success["iqm"], success["iqm_ci"]),
                        "success_mean": stats.fmt(success["mean"], success["mean_ci"]),
                        "collision_episodes_mean": stats.fmt(contacts["mean"], contacts["mean_ci"], 1),
                        "training_collision_steps_mean": stats.fmt(training["mean"], training["mean_ci"], 0)})
    return out


def append_runs(args: Args) -> str:
    """Evaluate ``args.append``'s run directories and add their rows to the end of the evaluation and
    the training tables of the existing ``<results>/table.md``; every other row stays as it is (the
    PD rows and the other runs are not rerun)."""
    table = Path(args.results) / "table.md"
    if not table.is_file():
        raise ValueError(f"--append needs an existing {table}; run the full report first")
    text = table.read_text().split(SEEDS_HEADING)[0]  # the across-seeds section is rebuilt below
    if TRAIN_HEADING not in text:
        raise ValueError(f"{table} has no training table ({TRAIN_HEADING.strip()!r}); rerun the full report")
    common = dict(episodes=args.episodes, seed=args.seed, video=args.video)
    for run in map(Path, args.append):
        if f"\n| {run.name} |" in text.split(TRAIN_HEADING)[1]:
            raise ValueError(f"{run.name} is already in {table}; rerun the full report to redo its rows")
        eval_rows, train_row = run_rows(run, common)
        head, tail = text.split(TRAIN_HEADING)
        new_eval = "".join(line + "\n" for line in evaluate.markdown(eval_rows).splitlines()[2:])
        new_train = "".join(line + "\n" for line in evaluate.markdown([train_row], TRAIN_COLUMNS).splitlines()[2:])
        text = head + new_eval + TRAIN_HEADING + tail + new_train
    runs = [(json.loads(p.read_text()), *run_rows(p.parent, common, reuse=True))  # their saved rows
            for p in sorted(Path(args.results).glob("*/args.json"))]
    text += _seeds_table(runs)
    table.write_text(text)
    print(text)
    return text


def _seeds_table(runs: list[tuple[dict, list[dict], dict]]) -> str:
    """The across-seeds section of ``table.md`` (``SEEDS_HEADING`` and its table; "" when no
    configuration has 2 seeds) over ``runs`` (``across_seeds``'s)."""
    seed_rows = across_seeds(runs)
    return SEEDS_HEADING + "\n" + evaluate.markdown(seed_rows, SEED_COLUMNS) if seed_rows else ""


def main(args: Args) -> str:
    if args.append:
        return append_runs(args)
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
    for shield in ("apf", "spheres", "none", "apf_damped"):  # the PD law on the arm with torque and joint limits
        rows.append(_evaluate(args.reuse, evaluate.Args(model="pd", shield=shield, limits=True,
                                                        out=str(results / f"pd_{shield}_limits" / "eval"),
                                                        **common)))
    # the PD law on randomized worlds and mismatched plants (train.common.DOMAIN_RANDOMIZATION)
    rows.append(_evaluate(args.reuse, evaluate.Args(model="pd", shield="apf", domain_randomization=True,
                                                    out=str(results / "pd_apf_randomized" / "eval"), **common)))
    for shield in ("apf", "none"):  # and under the braking governor (apf_envs.braking)
        rows.append(_evaluate(args.reuse, evaluate.Args(model="pd", shield=shield, limits=True, governor="braking",
                                                        out=str(results / f"pd_{shield}_governor" / "eval"),
                                                        **common)))
    # under the per-arm braking governor (each arm brakes on its own energy) and the split-travel one (one brake,
    # each arm charged its share of the travel)
    for governor, name in (("braking_per_arm", "per_arm"), ("braking_split", "split")):
        rows.append(_evaluate(args.reuse, evaluate.Args(model="pd", shield="apf", limits=True, governor=governor,
                                                        out=str(results / f"pd_apf_governor_{name}" / "eval"),
                                                        **common)))
    # in randomized worlds with limits and the governor, without and with integral action (EnvConfig.integral_gain:
    # the plant's droop, benchmarks/dr_droop.py), and with it but no limits
    governed = {"limits": True, "governor": "braking"}
    for kw, name in ((governed, "governor_randomized"),
                     ({**governed, "integral_gain": 1.0}, "governor_randomized_integral"),
                     ({"integral_gain": 1.0}, "randomized_integral")):
        rows.append(_evaluate(args.reuse, evaluate.Args(model="pd", shield="apf", domain_randomization=True, **kw,
                                                        out=str(results / f"pd_apf_{name}" / "eval"), **common)))
    train_rows, runs = [], []
    for record_path in sorted(results.glob("*/args.json")):
        eval_rows, train_row = run_rows(record_path.parent, common, args.reuse)
        rows += eval_rows
        train_rows.append(train_row)
        runs.append((json.loads(record_path.read_text()), eval_rows, train_row))
    text = (f"Evaluation: {args.episodes} held-out episodes (seeds {args.seed}..{args.seed + args.episodes - 1}), "
            "deterministic policies.\n\nThe PD law alone across base separations:\n\n"
            + evaluate.markdown(sweep, SWEEP_COLUMNS) + f"\nOn the training task ({task_separation:g} m):\n\n"
            + evaluate.markdown(rows) + TRAIN_HEADING + "\n" + evaluate.markdown(train_rows, TRAIN_COLUMNS)
            + _seeds_table(runs))
    (results / "table.md").write_text(text)
    print(text)
    return text


if __name__ == "__main__":
    main(tyro.cli(Args))
