"""Aggregates over seeds with confidence intervals, as reviewers of RL results expect.

Agarwal et al. 2021, "Deep Reinforcement Learning at the Edge of the Statistical Precipice"
(the ``rliable`` library): report the interquartile mean (IQM) over runs, with a stratified
bootstrap confidence interval (runs resampled with replacement within each task), rather than a
mean of few seeds with no interval. The same computation, in numpy and scipy:

- ``iqm(scores)``: the 25 % trimmed mean of every score, flattened (rliable's
  ``metrics.aggregate_iqm``: ``scipy.stats.trim_mean(scores, 0.25, axis=None)``);
- ``bootstrap_ci(scores, statistic)``: the percentile interval of ``statistic`` over
  ``reps`` stratified resamples (rliable's ``StratifiedBootstrap`` with its percentile method),
  seeded, so a table is reproducible.

``scores`` is (runs, tasks): one column per task (here one task per row of the results table),
one row per seed.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats


def _scores(scores) -> np.ndarray:
    x = np.asarray(scores, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] < 1 or x.shape[1] < 1:
        raise ValueError(f"scores must be (runs,) or (runs, tasks) with at least one run, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("scores must be finite numbers (a run without a value has no place in an aggregate)")
    return x


def iqm(scores) -> float:
    """The interquartile mean: the mean of the middle half of every score (25 % trimmed each side)."""
    return float(stats.trim_mean(_scores(scores), 0.25, axis=None))


def mean(scores) -> float:
    return float(np.mean(_scores(scores)))


def bootstrap_ci(scores, statistic=iqm, reps: int = 2000, confidence: float = 0.95, seed: int = 0):
    """(low, high): the percentile ``confidence`` interval of ``statistic`` over ``reps`` stratified
    bootstrap resamples of ``scores`` (runs, tasks): each task's runs drawn with replacement.
    One run gives a zero-width interval (nothing to resample), as rliable does."""
    x = _scores(scores)
    if not (isinstance(reps, int) and not isinstance(reps, bool) and reps >= 1):
        raise ValueError(f"reps must be an integer >= 1, got {reps!r}")
    if not (isinstance(confidence, float) and 0.0 < confidence < 1.0):
        raise ValueError(f"confidence must be a float in (0, 1), got {confidence!r}")
    rng = np.random.default_rng(seed)
    runs, tasks = x.shape
    values = np.empty(reps)
    for r in range(reps):
        idx = rng.integers(0, runs, size=(runs, tasks))
        values[r] = statistic(np.take_along_axis(x, idx, axis=0))
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(values, [tail, 100.0 - tail])
    return float(low), float(high)


def summary(scores, reps: int = 2000, seed: int = 0) -> dict:
    """IQM and mean over runs, each with its 95 % stratified bootstrap interval, and the run count."""
    x = _scores(scores)
    return {"runs": int(x.shape[0]), "iqm": iqm(x), "iqm_ci": bootstrap_ci(x, iqm, reps, seed=seed),
            "mean": mean(x), "mean_ci": bootstrap_ci(x, mean, reps, seed=seed)}


def fmt(value: float, ci: tuple[float, float], digits: int = 2) -> str:
    """``0.83 [0.79, 0.88]``."""
    if any(math.isnan(v) for v in (value, *ci)):
        return "nan"
    return f"{value:.{digits}f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"
