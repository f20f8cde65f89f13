"""``train.seeds``: one configuration over several seeds, each run resumable, collected into a
results table with its across-seeds row."""

import json

import pytest

from train import report, seeds

TINY = ["--num-envs", "2", "--n-steps", "64", "--batch-size", "64", "--n-epochs", "1", "--total-timesteps", "256",
        "--no-progress-bar", "--no-tensorboard", "--max-cycles", "20"]


def _table(results):
    """A table.md with an empty evaluation and training table (what --append needs)."""
    from train import evaluate

    results.mkdir()
    (results / "table.md").write_text("Evaluation.\n\n" + evaluate.markdown([]) + report.TRAIN_HEADING + "\n"
                                      + evaluate.markdown([], report.TRAIN_COLUMNS))


def test_two_seeds_train_collect_and_skip_when_run_again(tmp_path):
    runs, results = tmp_path / "runs", tmp_path / "results"
    _table(results)
    argv = ["ppo", "tiny", "--seeds", "0", "1", "--runs", str(runs), "--results", str(results), "--checkpoint-every",
            "64", "--episodes", "2", "--", *TINY]
    dirs = seeds.main(argv)
    assert [d.name for d in dirs] == ["tiny_s0", "tiny_s1"]
    for d, seed in zip(dirs, (0, 1)):
        record = json.loads((d / "args.json").read_text())
        assert record["args"]["seed"] == seed and record["args"]["checkpoint_every"] == 64
        assert json.loads((d / "checkpoint" / "state.json").read_text())["num_timesteps"] == 128  # 2nd rollout
        assert {p.name for p in (results / d.name).iterdir()} >= set(seeds.COLLECTED)
    text = (results / "table.md").read_text()
    train_table = text.split(report.TRAIN_HEADING)[1]
    assert "| tiny_s0 |" in train_table and "| tiny_s1 |" in train_table
    assert report.SEEDS_HEADING in text and "seeds 0, 1" in text.split(report.SEEDS_HEADING)[1]
    stamps = {d.name: (d / "model.zip").stat().st_mtime_ns for d in dirs}
    seeds.main(argv)  # everything finished and collected: nothing is trained or appended again
    assert {d.name: (d / "model.zip").stat().st_mtime_ns for d in dirs} == stamps
    assert (results / "table.md").read_text() == text


@pytest.mark.parametrize("argv, match", [
    (["ppo", "x", "--seeds"], "at least one seed"),
    (["ppo", "x", "--seeds", "1", "2", "1"], r"distinct; repeated: \[1\]"),
    (["ppo", "x", "--seeds", "-1"], "integers >= 0"),
    (["rllib", "x", "--seeds", "0"], "script must be one of"),
    (["ppo", "../x", "--seeds", "0"], "one path component"),
    (["ppo", "x", "--seeds", "0", "--", "--seed", "3"], "set by train.seeds"),
    (["ppo", "x", "--seeds", "0", "--checkpoint-every", "0"], "checkpoint_every must be an integer > 0"),
])
def test_bad_arguments_are_refused_naming_them(argv, match, tmp_path):
    with pytest.raises(ValueError, match=match):
        seeds.main(argv[:2] + ["--runs", str(tmp_path)] + argv[2:])


def test_a_randomized_runs_nominal_peer_is_its_configuration_and_seed_without_randomization(tmp_path):
    """``report.nominal_peer``: the run trained like a randomized-trained one in the nominal world
    (a governed DR run's peer is the governed run, not the first PPO of its shield)."""
    def run(name, seed=0, **args):
        (tmp_path / name).mkdir()
        record = {"algo": "ppo", "args": {"shield": "apf", "seed": seed, "run_dir": f"runs/{name}",
                                          "domain_randomization": False, "governor": None, **args}}
        (tmp_path / name / "args.json").write_text(json.dumps(record))
        return record

    run("ppo_apf")
    run("ppo_apf_governor", governor="braking", checkpoint_every=100_000)  # NOT_CONFIG differences are allowed
    run("ppo_apf_governor_s1", seed=1, governor="braking")
    cases = {"ppo_apf_dr": ({}, "ppo_apf"), "ppo_apf_governor_dr": ({"governor": "braking"}, "ppo_apf_governor"),
             "ppo_apf_governor_dr_s1": ({"governor": "braking", "seed": 1}, "ppo_apf_governor_s1"),
             "ppo_apf_governor_dr_s2": ({"governor": "braking", "seed": 2}, None),  # no nominal seed 2
             "ppo_apf_dr_lr": ({"learning_rate": 1e-4}, None)}  # no nominal run with that learning rate
    for name, (args, peer) in cases.items():
        record = run(name, domain_randomization=True, **args)
        found = report.nominal_peer(tmp_path / name, record)
        assert (found.name if found else None) == peer, name
