"""``train.figure``: the success-against-contacts plot and the learning curves, with where each
curve flattened."""

import csv
import json
import math

import pytest

from train import figure


def _progress(path, steps, success, keys=("time/total_timesteps", "rollout/success_rate")):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([keys[0], "other", keys[1]])
        for s, r in zip(steps, success):
            w.writerow([s, 1.0, "" if r is None else r])


def test_flattened_finds_the_plateau_and_a_curve_still_rising():
    steps = list(range(0, 1000, 10))
    step = [0.0 if s < 300 else 0.8 for s in steps]  # learned at 300, flat after
    assert 300 <= figure.flattened(steps, step) <= 340  # the trailing mean (5 points) reaches 0.75 by 340
    rising = [s / 1000 for s in steps]  # still learning at the end: not flattened
    assert figure.flattened(steps, rising) == steps[-1]
    collapse = [0.0 if s < 200 else 0.9 if s < 700 else 0.1 for s in steps]  # learned, then lost: its plateau
    assert 200 <= figure.flattened(steps, collapse) <= 240
    assert figure.flattened(steps, [0.0] * len(steps)) == 0  # never learned: flat from the start
    assert math.isnan(figure.flattened([], []))


def test_both_figures_from_a_results_folder(tmp_path):
    """Two runs, an SB3 one resumed once (its log in two parts, rows before the first episode
    without a success rate) and an RLlib one (its own column names); one evaluation row each."""
    sb3, rllib = tmp_path / "ppo_x", tmp_path / "rllib_x"
    for run in (sb3, rllib):
        (run / "eval").mkdir(parents=True)
    _progress(sb3 / "progress.part0.csv", [100, 200, 300], [None, 0.0, 0.2])
    _progress(sb3 / "progress.csv", [400, 500, 600], [0.6, 0.6, 0.6])
    _progress(rllib / "progress.csv", [1000, 2000], [0.1, 0.3], keys=("env_steps", "success_rate"))
    for run, shield in ((sb3, "apf"), (rllib, "none")):
        (run / "eval" / "summary.json").write_text(json.dumps(
            {"agent": run.name, "success_rate": 0.5, "collision_episodes": 10, "episodes": 100, "shield": shield}))
    assert figure.curve(sb3) == ([200.0, 300.0, 400.0, 500.0, 600.0], [0.0, 0.2, 0.6, 0.6, 0.6])
    out = figure.main(figure.Args(results=str(tmp_path), out=str(tmp_path / "safe_rl.png"),
                                  curves=str(tmp_path / "curves.png")))
    assert out.is_file() and (tmp_path / "curves.png").stat().st_size > 1000
    table = figure.draw_curves(tmp_path, tmp_path / "again.png")
    assert [r["run"] for r in table] == ["ppo_x", "rllib_x"]
    assert table[0]["flattened_at"] == 400.0 and table[1]["flattened_at"] == 2000.0  # at its best, 0.6 and 0.3
    assert [r["contacts"] for r in figure.rows(tmp_path)] == [0.1, 0.1]


def test_no_runs_is_refused(tmp_path):
    with pytest.raises(ValueError, match="no progress.csv"):
        figure.draw_curves(tmp_path, tmp_path / "c.png")
