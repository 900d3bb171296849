"""The project's one set of summary statistics and 95 % intervals.

* Proportions (success rates): Wilson's score interval, which stays inside [0, 1] and does
  not collapse to zero width at 0 % or 100 %.
* Means (returns, steps): Student t interval of the mean, so a 20-episode smoke run is not
  reported as more certain than it is (for 1,000 episodes it equals the normal one to
  three digits).

Used by ``garbi-eval`` (fast simulator), ``garbi-transfer`` (simulator and HIL settings)
and the dive review.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import ndtri, stdtrit

LEVEL = 0.95


def wilson_interval(successes: int, n: int, level: float = LEVEL) -> tuple[float, float]:
    """Wilson score interval for a success rate (``(0, 1)`` when there are no trials)."""
    if n == 0:
        return 0.0, 1.0
    z = float(ndtri(0.5 + level / 2))
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def t_interval(values, level: float = LEVEL) -> list[float] | None:
    """Student t interval of the mean; None for no values, zero width for one."""
    values = np.asarray(values, dtype=float)
    n = len(values)
    if n == 0:
        return None
    mean = float(values.mean())
    if n == 1:
        return [mean, mean]
    half = float(stdtrit(n - 1, 0.5 + level / 2) * values.std(ddof=1) / math.sqrt(n))
    return [mean - half, mean + half]


def mean_or_none(values) -> float | None:
    values = np.asarray(values, dtype=float)
    return float(values.mean()) if len(values) else None


def summarise(returns, steps, successes) -> dict:
    """Success rate, mean return, mean steps and mean steps of the successful episodes,
    each with its 95 % interval."""
    returns = np.asarray(returns, dtype=float)
    steps = np.asarray(steps, dtype=float)
    successes = np.asarray(successes, dtype=bool)
    n, k = len(returns), int(successes.sum())
    lo, hi = wilson_interval(k, n)
    return {
        "episodes": n,
        "successes": k,
        "success_rate": k / n if n else None,
        "success_rate_ci95": [lo, hi] if n else None,
        "mean_return": mean_or_none(returns),
        "mean_return_ci95": t_interval(returns),
        "mean_steps": mean_or_none(steps),
        "mean_steps_to_success": mean_or_none(steps[successes]),
        "mean_steps_to_success_ci95": t_interval(steps[successes]),
    }


# --- paired comparisons and seed summaries (the measurement protocol of docs/protocol.md) --
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 20261222
"""The bootstrap's own seeded stream: an interval is reproducible to the last digit."""


def bootstrap_mean_interval(values, level: float = LEVEL, resamples: int = BOOTSTRAP_RESAMPLES,
                            seed: int = BOOTSTRAP_SEED) -> list[float] | None:
    """Percentile bootstrap interval of the mean (resampling the values with replacement);
    None for no values, zero width for one. Makes no normality assumption, which matters for
    seed-level results that are skewed by one stuck run."""
    values = np.asarray(values, dtype=float)
    n = len(values)
    if n == 0:
        return None
    if n == 1:
        return [float(values[0])] * 2
    rng = np.random.default_rng(seed)
    means = np.empty(resamples)
    chunk = max(1, 2_000_000 // n)  # bounded memory for 1,000-target vectors
    for start in range(0, resamples, chunk):
        stop = min(resamples, start + chunk)
        means[start:stop] = values[rng.integers(0, n, size=(stop - start, n))].mean(axis=1)
    tail = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [tail, 1.0 - tail])
    return [float(lo), float(hi)]


def paired_difference(a, b, level: float = LEVEL) -> dict:
    """``a - b`` compared target by target (the same targets, the same order): the mean
    difference with its t and bootstrap intervals, and how many targets each side wins.

    Pairing removes the variance the two share (easy and hard targets), which is what makes
    differences of a fraction of a step visible on 1,000 targets."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired values need one shape, got {a.shape} and {b.shape}")
    d = a - b
    t_ci = t_interval(d, level)
    boot = bootstrap_mean_interval(d, level)
    return {
        "targets": int(len(d)),
        "mean_difference": mean_or_none(d),
        "difference_ci95_t": t_ci,
        "difference_ci95_bootstrap": boot,
        "excludes_zero": bool(boot is not None and (boot[0] > 0.0 or boot[1] < 0.0)),
        "wins": int((d > 0).sum()),
        "ties": int((d == 0).sum()),
        "losses": int((d < 0).sum()),
    }


def seed_summary(values, level: float = LEVEL) -> dict:
    """One learner over several seeds: median and interquartile range (robust to a stuck
    seed), mean with its bootstrap interval, and the extremes."""
    values = np.asarray(values, dtype=float)
    if len(values) == 0:
        return {"seeds": 0}
    q25, median, q75 = np.quantile(values, [0.25, 0.5, 0.75])
    return {
        "seeds": int(len(values)),
        "median": float(median),
        "iqr": [float(q25), float(q75)],
        "mean": float(values.mean()),
        "mean_ci95_bootstrap": bootstrap_mean_interval(values, level),
        "min": float(values.min()),
        "max": float(values.max()),
    }
