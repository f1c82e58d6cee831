"""Intervals over training seeds: the unit of evidence of every study whose outcome is all or nothing per seed.

A cell's evaluation episodes all come from one trained policy, and its success is often 0% or 100%, so the episodes
are not independent draws and a pooled (Wilson) interval over them says more than the data do. These helpers take one
value per training seed (a success rate, an area under a learning curve) and give Student's t interval of their mean,
a percentile bootstrap over seeds, and Welch's interval for the difference of two independent sets of seeds. Written
here rather than taken from SciPy alone because each is a few lines around ``scipy.stats.t`` with the lab's
conventions (one seed: an infinite interval; rates clipped to [0, 1] in :func:`seed_summary`).
"""

from __future__ import annotations

import math

import numpy as np


def seed_interval(values, confidence: float = 0.95) -> tuple[float, float, float]:
    """``(mean, low, high)`` over training seeds: Student's t interval of the mean of per-seed values ``[n]``.

    The unit of evidence is the training seed: a cell's 100 evaluation episodes share one policy, whose success is
    often all or nothing, so the episodes are not independent draws. With one seed the interval is ``(-inf, inf)``.
    """
    from scipy import stats

    x = np.asarray(values, float)
    if x.ndim != 1 or len(x) == 0 or not np.all(np.isfinite(x)):
        raise ValueError(f"need a non-empty list of finite per-seed values; got {values!r}.")
    mean = float(x.mean())
    if len(x) < 2:
        return mean, -math.inf, math.inf
    half = float(stats.t.ppf(0.5 + confidence / 2, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x)))
    return mean, mean - half, mean + half


def seed_bootstrap_interval(values, confidence: float = 0.95, resamples: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap of the mean over training seeds (resampling seeds, not episodes)."""
    x = np.asarray(values, float)
    rng = np.random.default_rng([seed, len(x)])
    means = x[rng.integers(0, len(x), size=(resamples, len(x)))].mean(-1)
    lo, hi = np.quantile(means, [0.5 - confidence / 2, 0.5 + confidence / 2])
    return float(lo), float(hi)


def seed_summary(rates) -> dict:
    """Per-seed success rates -> ``seed_mean``, ``seed_ci95`` (t, clipped to [0, 1]; ``None`` with one seed),
    ``seed_bootstrap_ci95`` and ``seeds``."""
    mean, lo, hi = seed_interval(rates)
    finite = math.isfinite(lo)
    return {"seed_mean": mean, "seeds": len(rates), "seed_ci95": [max(0.0, lo), min(1.0, hi)] if finite else None,
            "seed_bootstrap_ci95": list(seed_bootstrap_interval(rates)) if finite else None}


def seed_change(first: list[float], second: list[float], confidence: float = 0.95) -> tuple[float, float, float]:
    """``(mean, low, high)`` of ``mean(second) - mean(first)`` for two independent sets of per-seed values (Welch's t),
    e.g. the per-seed PPL - CPL differences on homogeneous and on heterogeneous data."""
    from scipy import stats

    x, y = np.asarray(first, float), np.asarray(second, float)
    d = float(y.mean() - x.mean())
    if len(x) < 2 or len(y) < 2:
        return d, -math.inf, math.inf
    vx, vy = x.var(ddof=1) / len(x), y.var(ddof=1) / len(y)
    se = math.sqrt(vx + vy)
    if se == 0:
        return d, d, d
    dof = (vx + vy) ** 2 / (vx**2 / (len(x) - 1) + vy**2 / (len(y) - 1))
    half = float(stats.t.ppf(0.5 + confidence / 2, dof) * se)
    return d, d - half, d + half


def area_under_curve(x, y) -> float:
    """The normalised area under a learning curve: ``(1 / (x_K - x_0)) * trapezoid(y, x)``, e.g. success ``y [K]``
    against environment steps ``x [K]`` (increasing), so a curve at 1 throughout has area 1."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.ndim != 1 or x.shape != y.shape or len(x) < 2 or not np.all(np.diff(x) > 0):
        raise ValueError(f"need matching 1-d x and y with at least two points and x increasing; got shapes {x.shape} and {y.shape}.")
    return float(np.sum((y[1:] + y[:-1]) * np.diff(x)) / 2 / (x[-1] - x[0]))
