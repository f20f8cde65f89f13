"""Train one configuration over several seeds, one after another, each run resumable.

    python -m train.seeds ppo ppo_apf_governor --seeds 1 2 3 4 --results results -- --limits --governor braking

runs ``python -m train.ppo --limits --governor braking`` once per seed, seed k into
``<runs>/<name>_s<k>`` with ``--checkpoint-every`` and ``--resume``: a seed whose run finished
(its ``safety.json`` is written) is skipped, and one that was interrupted goes on from its last
checkpoint (``train.common``, "--resume"). So the whole command, interrupted anywhere (a session's
end, a killed process), is resumed by running it again. With ``--results``, every finished run's
model, arguments, log and safety record are copied to ``<results>/<name>_s<k>`` and its rows
appended to ``<results>/table.md`` (``train.report --append``, which also refreshes the table of
interquartile means and intervals across seeds).

The scripts: the SB3 ones (``SCRIPTS``), whose runs checkpoint and resume. The arguments after
``--`` are the script's own, except those this runner sets (``OWN``).
"""

from __future__ import annotations

import argparse
import importlib
import re
import shutil
import sys
from pathlib import Path

import tyro

SCRIPTS = ("ppo", "ppo_lag", "ppo_shared", "sac")
OWN = ("--seed", "--run-dir", "--checkpoint-every", "--resume", "--no-resume")
COLLECTED = ("model.zip", "args.json", "progress.csv", "safety.json")


def check(script: str, name: str, seeds, extra) -> list[int]:
    """The seeds as a list, once the arguments are checked: a known script, a name that is one path
    component, seeds a non-empty list of distinct integers >= 0, and none of ``OWN`` in ``extra``."""
    if script not in SCRIPTS:
        raise ValueError(f"script must be one of {SCRIPTS} (the SB3 scripts, which resume), got {script!r}")
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name or ""):
        raise ValueError(f"name must be one path component of letters, digits, '_', '.' or '-', got {name!r}")
    seeds = list(seeds or [])
    if not seeds:
        raise ValueError("seeds must name at least one seed, got none")
    if any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds):
        raise ValueError(f"seeds must be integers >= 0, got {seeds!r}")
    repeated = sorted({s for s in seeds if seeds.count(s) > 1})
    if repeated:
        raise ValueError(f"seeds must be distinct; repeated: {repeated}")
    own = [a for a in extra if a.split("=")[0] in OWN]
    if own:
        raise ValueError(f"{own} are set by train.seeds for every seed ({', '.join(OWN)}); leave them out of the "
                         f"script's arguments")
    return seeds


def run(script: str, name: str, seeds, extra=(), runs: str = "runs", results: str | None = None,
        checkpoint_every: int = 100_000, episodes: int = 100) -> list[Path]:
    """Train ``script`` with ``extra`` once per seed (module docstring); returns the run directories.
    ``checkpoint_every`` [env steps] > 0; ``episodes``: the held-out episodes of each appended row."""
    seeds = check(script, name, seeds, list(extra))
    if isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, int) or checkpoint_every <= 0:
        raise ValueError(f"checkpoint_every must be an integer > 0 [env steps], got {checkpoint_every!r}")
    module = importlib.import_module(f"train.{script}")
    out = []
    for seed in seeds:
        run_dir = Path(runs) / f"{name}_s{seed}"
        if (run_dir / "safety.json").is_file():
            print(f"[seeds] {run_dir} is finished: skipped")
        else:
            argv = [*extra, "--seed", str(seed), "--run-dir", str(run_dir), "--checkpoint-every",
                    str(checkpoint_every), "--resume"]
            print(f"[seeds] train.{script} {' '.join(argv)}")
            module.main(tyro.cli(module.Args, args=argv))
        out.append(run_dir)
        if results is not None:
            collect(run_dir, Path(results), episodes)
    return out


def collect(run_dir: Path, results: Path, episodes: int) -> None:
    """Copy a finished run's ``COLLECTED`` files (and a resumed run's earlier logs,
    ``progress.part<k>.csv``) to ``results/<run name>`` and append its rows to
    ``results/table.md``; a run already there is left as it is."""
    from train import report

    dest = results / run_dir.name
    if (dest / "safety.json").is_file():
        print(f"[seeds] {dest} is collected: skipped")
        return
    dest.mkdir(parents=True, exist_ok=True)
    for f in COLLECTED:
        shutil.copy2(run_dir / f, dest / f)
    for part in run_dir.glob("progress.part*.csv"):  # a resumed run's earlier log (``train.common.read_progress``)
        shutil.copy2(part, dest / part.name)
    report.main(report.Args(results=str(results), append=(str(dest),), episodes=episodes))


def main(argv=None) -> list[Path]:
    argv = sys.argv[1:] if argv is None else list(argv)
    ours, extra = (argv[:argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    p = argparse.ArgumentParser(prog="python -m train.seeds", description=__doc__.split("\n\n")[0])
    p.add_argument("script", help=f"the training script: one of {', '.join(SCRIPTS)}")
    p.add_argument("name", help="the configuration's name: seed k runs in <runs>/<name>_s<k>")
    p.add_argument("--seeds", type=int, nargs="*", default=[], help="the seeds, distinct integers >= 0")
    p.add_argument("--runs", default="runs", help="where the run directories go (default: runs)")
    p.add_argument("--results", default=None, help="copy each finished run here and append its rows to table.md")
    p.add_argument("--checkpoint-every", type=int, default=100_000, help="env steps between checkpoints (> 0)")
    p.add_argument("--episodes", type=int, default=100, help="held-out episodes of each appended row")
    a = p.parse_args(ours)
    return run(a.script, a.name, a.seeds, extra, a.runs, a.results, a.checkpoint_every, a.episodes)


if __name__ == "__main__":
    main()
