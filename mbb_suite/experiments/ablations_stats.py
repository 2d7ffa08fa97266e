"""The ablation study's statistics (:mod:`mbb_suite.experiments.ablations`): the IQM over seeds, its 95 %
bootstrap CI, and the CI of an effect (the difference of two arms' IQMs, each arm resampled on its own)."""

from __future__ import annotations

import math

import numpy as np

BOOTSTRAP = 2000


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle half, ``scipy.stats.trim_mean(x, 0.25)`` computed as
    scipy does (the same partition and mean, so the same bits) without its per-call overhead (~30x: the
    bootstrap calls it tens of thousands of times per report)."""
    a = np.asarray(values, dtype=float).ravel()
    if a.size == 0:
        return math.nan
    low = int(0.25 * a.size)
    high = a.size - low
    return float(np.mean(np.partition(a, (low, high - 1))[low:high]))


def bootstrap_ci(values: np.ndarray, rng: np.random.Generator, n: int = BOOTSTRAP) -> tuple[float, float]:
    values = np.asarray(values, dtype=float)
    if len(values) < 2:
        return (math.nan, math.nan)
    stats = [iqm(rng.choice(values, len(values))) for _ in range(n)]
    return float(np.percentile(stats, 2.5)), float(np.percentile(stats, 97.5))


def effect_ci(mbb: np.ndarray, base: np.ndarray, rng: np.random.Generator, n: int = BOOTSTRAP) -> tuple[float, float]:
    """95 % CI of IQM(mbb) - IQM(base), each arm's seeds resampled on their own (stratified by arm)."""
    if len(mbb) < 2 or len(base) < 2:
        return (math.nan, math.nan)
    stats = [iqm(rng.choice(mbb, len(mbb))) - iqm(rng.choice(base, len(base))) for _ in range(n)]
    return float(np.percentile(stats, 2.5)), float(np.percentile(stats, 97.5))
