"""Confidence intervals of evaluation means: a paired percentile bootstrap over scenes.

Evaluation values come as `(S, M, N)` arrays: S seeds, M compared quantities (samplers,
samplers x N, metrics), N scenes. A value per scene is first averaged over the seeds (the
seeds are repeated draws on the same scene, not independent scenes); the scenes are then
resampled with replacement. The resample is PAIRED: it depends only on (N, num_resamples,
seed), so every quantity of one call, and every call with the same N and seed, sees the same
resampled scene indices. The difference of two quantities therefore has its own interval
(`paired_difference_ci`), usually much narrower than either interval when scenes vary more
than samplers do.

`intervals_separate(a, b)` is the rule the report uses for a claim: two 95 % intervals that
do not overlap.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "DEFAULT_RESAMPLES",
    "bootstrap_means",
    "intervals_separate",
    "mean_and_ci",
    "paired_bootstrap_ci",
    "paired_difference_ci",
    "resample_counts",
]

DEFAULT_RESAMPLES = 2000
LEVEL = 0.95


def _per_scene(values: np.ndarray | Sequence) -> np.ndarray:
    """(M, N) seed-averaged per-scene values of a (N,), (M, N) or (S, M, N) input."""
    v = np.asarray(values, np.float64)
    if v.ndim == 1:
        v = v[None]
    elif v.ndim == 3:
        v = v.mean(0)
    elif v.ndim != 2:
        raise ValueError(f"expected values of shape (N,), (M, N) or (S, M, N), got {v.shape}")
    if v.shape[-1] < 1:
        raise ValueError("need at least one scene")
    return v


def resample_counts(num_scenes: int, num_resamples: int, seed: int) -> np.ndarray:
    """(R, N) how often each scene appears in each bootstrap resample (rows sum to N).

    A function of (num_scenes, num_resamples, seed) only: this is what pairs the intervals.
    """
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, num_scenes, size=(num_resamples, num_scenes))
    counts = np.zeros((num_resamples, num_scenes), np.float64)
    np.add.at(counts, (np.arange(num_resamples)[:, None], idx), 1.0)
    return counts


def bootstrap_means(
    values: np.ndarray | Sequence, num_resamples: int = DEFAULT_RESAMPLES, seed: int = 0
) -> np.ndarray:
    """(M, R) means of the M quantities over each of R paired scene resamples."""
    v = _per_scene(values)
    counts = resample_counts(v.shape[-1], num_resamples, seed)
    return v @ counts.T / v.shape[-1]


def paired_bootstrap_ci(
    values: np.ndarray | Sequence,
    num_resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
    level: float = LEVEL,
) -> np.ndarray:
    """Percentile intervals `[lo, hi]` of the mean over scenes.

    Args:
      values: `(N,)` -> returns `(2,)`; `(M, N)` or `(S, M, N)` (averaged over S first)
        -> returns `(M, 2)`.
      num_resamples, seed: the bootstrap (the same for every quantity of the call).
      level: coverage (0.95: the 2.5 % and 97.5 % quantiles).

    Non-finite per-scene values give a non-finite interval (the mean is not defined).
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    squeeze = np.asarray(values).ndim == 1
    v = _per_scene(values)
    finite = np.all(np.isfinite(v), -1)
    boot = bootstrap_means(np.where(np.isfinite(v), v, 0.0), num_resamples, seed)
    alpha = 0.5 * (1.0 - level)
    ci = np.quantile(boot, [alpha, 1.0 - alpha], axis=-1).T  # (M, 2)
    ci = np.where(finite[:, None], ci, np.nan)
    return ci[0] if squeeze else ci


def paired_difference_ci(
    a: np.ndarray | Sequence,
    b: np.ndarray | Sequence,
    num_resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
    level: float = LEVEL,
) -> np.ndarray:
    """Interval of mean(a) - mean(b) over the same scene resamples (a, b: same shape).

    Seeds are averaged separately (a and b may have been drawn with different seed counts:
    pass `(N,)` per-scene averages then)."""
    da, db = _per_scene(a), _per_scene(b)
    if da.shape != db.shape:
        raise ValueError(f"paired_difference_ci: shapes differ, {da.shape} vs {db.shape}")
    out = paired_bootstrap_ci(da - db, num_resamples, seed, level)
    return out[0] if np.asarray(a).ndim == 1 else out


def mean_and_ci(
    values: np.ndarray | Sequence,
    num_resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
    level: float = LEVEL,
) -> tuple[float, list[float]]:
    """(mean, [lo, hi]) of one quantity: `(N,)` per-scene or `(S, N)` seeds x scenes."""
    v = np.asarray(values, np.float64)
    if v.ndim == 2:
        v = v.mean(0)
    lo, hi = paired_bootstrap_ci(v, num_resamples, seed, level)
    return float(np.mean(v)), [float(lo), float(hi)]


def intervals_separate(a: Sequence[float] | None, b: Sequence[float] | None) -> bool:
    """True when the intervals `[lo, hi]` do not overlap (False when either is missing or
    not finite: no claim without an interval)."""
    if a is None or b is None:
        return False
    vals = [a[0], a[1], b[0], b[1]]
    if any(v is None or not np.isfinite(v) for v in vals):
        return False
    return bool(a[1] < b[0] or b[1] < a[0])
