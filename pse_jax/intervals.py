"""95 % confidence intervals over seeds (``scipy.stats``): every comparison reports these.

Student-t for the mean of per-seed finals, Welch's t for a difference of two means. With 8 seeds
per cell and one task per cell a t interval is the standard choice for roughly symmetric finals;
rliable's interquartile mean with stratified bootstrap is built to aggregate normalised scores
over many tasks, and on one task of 8 seeds it would discard half of them (docs/design.md §13).
"""

from __future__ import annotations

import math

import numpy as np

CONFIDENCE = 0.95


def mean_interval(x, confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """``(mean, low, high)``: the Student-t interval of the mean of ``x`` (nan bounds for n < 2;
    nan values, seeds without a finished episode, are left out)."""
    from scipy import stats

    x = np.asarray(x, np.float64)
    x = x[~np.isnan(x)]
    if x.size == 0:
        return math.nan, math.nan, math.nan
    m = float(x.mean())
    if x.size < 2:
        return m, math.nan, math.nan
    if np.all(x == x[0]):
        return m, m, m
    lo, hi = stats.ttest_1samp(x, 0.0).confidence_interval(confidence)
    return m, float(lo), float(hi)


def difference_interval(x, y, confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """``(mean(x) - mean(y), low, high)``: Welch's t interval of a difference of two means."""
    from scipy import stats

    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    x, y = x[~np.isnan(x)], y[~np.isnan(y)]
    d = float(x.mean() - y.mean()) if x.size and y.size else math.nan
    if x.size < 2 or y.size < 2:
        return d, math.nan, math.nan
    if np.all(x == x[0]) and np.all(y == y[0]):
        return d, d, d
    lo, hi = stats.ttest_ind(x, y, equal_var=False).confidence_interval(confidence)
    return d, float(lo), float(hi)


def band(values, confidence: float = CONFIDENCE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(mean, low, high)`` per column of ``values [seeds, points]``: a learning curve's t band
    (nan entries left out; a column with fewer than two values has no band)."""
    from scipy import stats

    values = np.asarray(values, np.float64)
    n = np.sum(~np.isnan(values), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.nansum(values, axis=0) / n
        sd = np.sqrt(np.nansum((values - mean) ** 2, axis=0) / (n - 1))
        half = stats.t.ppf(0.5 + confidence / 2, np.maximum(n - 1, 1)) * sd / np.sqrt(n)
    half = np.where(n >= 2, half, np.nan)
    return mean, mean - half, mean + half


def curve(steps, values, confidence: float = CONFIDENCE):
    """``(steps, mean, low, high)`` of a learning curve ``values [seeds, points]`` at the points
    where some seed has a value: an update in which no episode ended (most formation updates) has
    none, and leaving it out joins the line across it instead of breaking it."""
    mean, low, high = band(values, confidence)
    has = ~np.isnan(mean)
    return np.asarray(steps)[has], mean[has], low[has], high[has]
