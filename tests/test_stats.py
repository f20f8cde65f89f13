"""train/stats.py against rliable (Agarwal et al. 2021): the interquartile mean exactly, and the
stratified bootstrap's 95 % percentile interval to the resampling noise of 2,000 draws."""

import numpy as np
import pytest

from train import stats

rliable = pytest.importorskip("rliable")


@pytest.mark.parametrize("shape", [(5, 1), (3, 1), (20, 1), (10, 4), (7, 3)])
def test_iqm_and_intervals_are_rliables(shape):
    """The IQM and the mean equal rliable's to rounding at every shape; each interval holds its
    point and lies within the scores' range; with 7 runs or more (a bootstrap distribution of many
    distinct values) both endpoints are within 0.35 standard errors of rliable's, seeded. With 3
    or 5 runs the resampled IQM takes few values, and two seeded resamplings differ by a whole
    order statistic."""
    from rliable import library as rly
    from rliable import metrics

    rng = np.random.default_rng(sum(shape))
    x = rng.beta(4.0, 2.0, size=shape)
    assert stats.iqm(x) == pytest.approx(float(metrics.aggregate_iqm(x)), abs=1e-15)
    assert stats.mean(x) == pytest.approx(float(metrics.aggregate_mean(x)), abs=1e-15)
    point, ci = rly.get_interval_estimates({"m": x}, lambda s: np.array([metrics.aggregate_iqm(s),
                                                                         metrics.aggregate_mean(s)]), reps=4000,
                                           random_state=np.random.RandomState(7))
    ours = stats.summary(x, reps=4000)
    spread = float(np.std(x)) / np.sqrt(x.shape[0])  # the interval's scale: a bound far off is a different method
    for k, (value, key) in enumerate(((ours["iqm"], "iqm_ci"), (ours["mean"], "mean_ci"))):
        assert value == pytest.approx(point["m"][k], abs=1e-15)
        low, high = ours[key]
        assert x.min() <= low <= value <= high <= x.max()
        if shape[0] >= 7:
            assert abs(low - ci["m"][0, k]) < 0.35 * spread and abs(high - ci["m"][1, k]) < 0.35 * spread


def test_one_run_has_a_zero_width_interval_and_bad_scores_are_refused():
    assert stats.bootstrap_ci([0.7]) == (0.7, 0.7)
    for bad, match in (([], "at least one run"), ([0.5, float("nan")], "finite"), (np.zeros((2, 2, 2)), "shape")):
        with pytest.raises(ValueError, match=match):
            stats.iqm(bad)
    with pytest.raises(ValueError, match="reps must be an integer >= 1"):
        stats.bootstrap_ci([0.5, 0.6], reps=0)
    assert stats.fmt(0.8312, (0.79, 0.88)) == "0.83 [0.79, 0.88]"


def test_the_report_aggregates_the_seeds_of_one_configuration():
    """Three seeds of one configuration and one lone run: one row over the three (IQM and mean with
    their intervals, from the rows' success rates and contact counts), none for the lone run."""
    from train import report

    def run(seed, success, contacts, algo="ppo", lr=3e-4):
        record = {"algo": algo, "args": {"seed": seed, "run_dir": f"runs/x{seed}", "learning_rate": lr}}
        row = {"agent": f"ppo (apf-trained, seed {seed})", "success_rate": success, "collision_episodes": contacts}
        return record, [row], {"collision_steps": 10 * seed}

    runs = [run(0, 0.8, 0), run(1, 0.9, 1), run(2, 0.7, 2), run(0, 0.5, 0, lr=1e-3)]
    rows = report.across_seeds(runs)
    assert len(rows) == 1 and rows[0]["seeds"] == 3 and rows[0]["agent"] == "ppo (apf-trained, seeds 0, 1, 2)"
    success = stats.summary([0.8, 0.9, 0.7])
    assert rows[0]["success_iqm"] == stats.fmt(success["iqm"], success["iqm_ci"])
    assert rows[0]["success_mean"].startswith("0.80 [")
    assert rows[0]["collision_episodes_mean"].startswith("1.0 [")
    assert rows[0]["training_collision_steps_mean"].startswith("10 [")


def test_an_env_option_at_its_default_is_one_configuration_with_a_run_recorded_before_it():
    """A run recorded before an env option existed ran at that option's default: it and a run that
    records the default are one configuration (stop 39's walkway seed 1, with ``observe_action``
    False, and seed 0, recorded before it); a run at another value is not."""
    from train import report

    old = {"algo": "ppo", "args": {"seed": 0, "bodies": "walkway", "limits": True}}
    new = {"algo": "ppo", "args": {"seed": 1, "bodies": "walkway", "limits": True, "observe_action": False}}
    other = {"algo": "ppo", "args": {"seed": 2, "bodies": "walkway", "limits": True, "observe_action": True}}
    assert report.config(old) == report.config(new) != report.config(other)
    assert report.config(old) != report.config({"algo": "ppo", "args": {"seed": 0, "bodies": "walkway"}})
