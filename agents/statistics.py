"""The interval estimates every evaluation and benchmark reports: Wilson intervals of rates, Student-t intervals of
means and percentile bootstrap intervals (paired over seeds where the samples are), all at 95 %."""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence

import numpy as np
from scipy import stats

CONFIDENCE = 0.95


def wilson_interval(successes: int, n: int) -> list[float]:
    """Wilson 95 % interval ``[low, high]`` of the rate ``successes / n`` (``[nan, nan]`` when ``n`` is 0)."""
    if n == 0:
        return [float("nan"), float("nan")]
    ci = stats.binomtest(successes, n).proportion_ci(confidence_level=CONFIDENCE, method="wilson")
    return [float(ci.low), float(ci.high)]


def mean_interval(values: np.ndarray) -> list[float]:
    """Student-t 95 % interval ``[low, high]`` of the mean of ``values`` [N] (``[nan, nan]`` when N < 2)."""
    if len(values) < 2:
        return [float("nan"), float("nan")]
    half = stats.t.ppf(0.5 + CONFIDENCE / 2, len(values) - 1) * values.std(ddof=1) / math.sqrt(len(values))
    return [float(values.mean() - half), float(values.mean() + half)]


def bootstrap_interval(
    data: Sequence[np.ndarray],
    statistic: Callable[..., np.ndarray],
    rng: np.random.Generator,
    n_resamples: int,
    paired: bool = False,
) -> list[float]:
    """95 % percentile interval ``[low, high]`` of ``statistic`` by a bootstrap of ``data`` (samples of length N;
    ``paired``: resampled together, e.g. the same seeds under two settings); ``[nan, nan]`` when N < 2.

    ``statistic(*samples, axis=-1)`` must be vectorized over ``axis``. Degenerate resamples (a constant sample,
    an infinite statistic) give no warning: their interval is what the percentiles say.
    """
    if len(data[0]) < 2:
        return [float("nan"), float("nan")]
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        res = stats.bootstrap(
            tuple(data),
            statistic,
            paired=paired,
            vectorized=True,
            confidence_level=CONFIDENCE,
            method="percentile",
            n_resamples=n_resamples,
            rng=rng,
        )
    return [float(res.confidence_interval.low), float(res.confidence_interval.high)]
