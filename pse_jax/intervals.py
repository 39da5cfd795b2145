"""95 % confidence intervals over seeds (``scipy.stats``): every comparison reports these.

Student-t for the mean of per-seed finals, Welch's t for a difference of two means; below 3 seeds
no interval at all, and an interval never leaves the range of the metric (a rate in [0, 1], a
count >= 0; ``_clip``). With 8 seeds
per cell and one task per cell a t interval is the standard choice for roughly symmetric finals;
rliable's interquartile mean with stratified bootstrap is built to aggregate normalised scores
over many tasks, and on one task of 8 seeds it would discard half of them (docs/design.md §13).
"""

from __future__ import annotations

import math

import numpy as np

CONFIDENCE = 0.95
MIN_SEEDS = 3  # fewer: no interval (on 2 seeds a t interval has 1 degree of freedom: t = 12.7)
NO_INTERVAL = f"no interval below {MIN_SEEDS} seeds"

Bounds = tuple  # (low, high) a metric cannot leave; None: unbounded on that side


def _clip(low: float, high: float, bounds: Bounds | None) -> tuple[float, float]:
    """An interval intersected with the values the quantity can take. The true mean is always
    in range, so the intersection covers it whenever the interval does: the coverage is kept
    and the interval stops claiming a capture rate above 1 or a negative count."""
    if bounds is None:
        return low, high
    lo_b, hi_b = bounds
    if lo_b is not None:
        low, high = max(low, lo_b), max(high, lo_b)
    if hi_b is not None:
        low, high = min(low, hi_b), min(high, hi_b)
    return low, high


def mean_interval(
    x, confidence: float = CONFIDENCE, bounds: Bounds | None = None
) -> tuple[float, float, float]:
    """``(mean, low, high)``: the Student-t interval of the mean of ``x``, within ``bounds`` (the
    metric's range, e.g. ``(0, 1)`` for a rate; see ``_clip``). Below ``MIN_SEEDS`` values the
    bounds are nan (``NO_INTERVAL``); nan values, seeds without a finished episode, are left
    out."""
    from scipy import stats

    x = np.asarray(x, np.float64)
    x = x[~np.isnan(x)]
    if x.size == 0:
        return math.nan, math.nan, math.nan
    m = float(x.mean())
    if x.size < MIN_SEEDS:
        return m, math.nan, math.nan
    if np.all(x == x[0]):
        return m, m, m
    lo, hi = stats.ttest_1samp(x, 0.0).confidence_interval(confidence)
    return (m, *_clip(float(lo), float(hi), bounds))


def difference_interval(
    x, y, confidence: float = CONFIDENCE, bounds: Bounds | None = None
) -> tuple[float, float, float]:
    """``(mean(x) - mean(y), low, high)``: Welch's t interval of a difference of two means, within
    the differences two values in ``bounds`` can have; nan bounds below ``MIN_SEEDS`` on a side."""
    from scipy import stats

    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    x, y = x[~np.isnan(x)], y[~np.isnan(y)]
    d = float(x.mean() - y.mean()) if x.size and y.size else math.nan
    if x.size < MIN_SEEDS or y.size < MIN_SEEDS:
        return d, math.nan, math.nan
    if np.all(x == x[0]) and np.all(y == y[0]):
        return d, d, d
    lo, hi = stats.ttest_ind(x, y, equal_var=False).confidence_interval(confidence)
    if bounds is not None and None not in bounds:
        span = bounds[1] - bounds[0]
        return (d, *_clip(float(lo), float(hi), (-span, span)))
    return d, float(lo), float(hi)


def format_interval(low: float, high: float, digits: int = 3, sign: bool = False) -> str:
    """``[low, high]``, or ``[no interval below 3 seeds]`` when there is none."""
    if math.isnan(low) or math.isnan(high):
        return f"[{NO_INTERVAL}]"
    f = f"{{:{'+' if sign else ''}.{digits}f}}"
    return f"[{f.format(low)}, {f.format(high)}]"


def band(values, confidence: float = CONFIDENCE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(mean, low, high)`` per column of ``values [seeds, points]``: a learning curve's t band
    (nan entries left out; a column with fewer than ``MIN_SEEDS`` values has no band)."""
    from scipy import stats

    values = np.asarray(values, np.float64)
    n = np.sum(~np.isnan(values), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.nansum(values, axis=0) / n
        sd = np.sqrt(np.nansum((values - mean) ** 2, axis=0) / (n - 1))
        half = stats.t.ppf(0.5 + confidence / 2, np.maximum(n - 1, 1)) * sd / np.sqrt(n)
    half = np.where(n >= MIN_SEEDS, half, np.nan)
    return mean, mean - half, mean + half


def curve(steps, values, confidence: float = CONFIDENCE):
    """``(steps, mean, low, high)`` of a learning curve ``values [seeds, points]`` at the points
    where some seed has a value: an update in which no episode ended (most formation updates) has
    none, and leaving it out joins the line across it instead of breaking it."""
    mean, low, high = band(values, confidence)
    has = ~np.isnan(mean)
    return np.asarray(steps)[has], mean[has], low[has], high[has]
