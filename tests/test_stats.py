"""The paired bootstrap against independent references (a normal-approximation interval and
hand-computed cases), and its pairing."""

from __future__ import annotations

import numpy as np
import pytest

from flowplan_jax import stats


def test_large_gaussian_sample_matches_the_normal_approximation():
    rng = np.random.default_rng(1)
    x = rng.normal(3.0, 2.0, size=4000)
    lo, hi = stats.paired_bootstrap_ci(x, num_resamples=4000, seed=0)
    half = 1.959964 * x.std(ddof=1) / np.sqrt(x.size)
    assert lo == pytest.approx(x.mean() - half, abs=0.1 * half)
    assert hi == pytest.approx(x.mean() + half, abs=0.1 * half)


def test_hand_cases():
    # constant scenes: no uncertainty
    np.testing.assert_allclose(stats.paired_bootstrap_ci([2.5] * 7), [2.5, 2.5])
    # two scenes 0 and 1: resampled means 0, 0.5, 1 with probabilities 1/4, 1/2, 1/4, so
    # the 2.5 % and 97.5 % quantiles are 0 and 1
    np.testing.assert_allclose(stats.paired_bootstrap_ci([0.0, 1.0], num_resamples=4000),
                               [0.0, 1.0])
    # counts: every resample holds N scenes
    counts = stats.resample_counts(5, 100, seed=3)
    np.testing.assert_array_equal(counts.sum(1), 5)


def test_seeds_are_averaged_before_resampling():
    rng = np.random.default_rng(2)
    v = rng.normal(size=(3, 2, 50))
    np.testing.assert_allclose(stats.paired_bootstrap_ci(v), stats.paired_bootstrap_ci(v.mean(0)))
    mean, ci = stats.mean_and_ci(v[:, 0])
    assert mean == pytest.approx(v[:, 0].mean())
    np.testing.assert_allclose(ci, stats.paired_bootstrap_ci(v[:, 0].mean(0)))


def test_resamples_are_paired_and_differences_have_their_own_interval():
    rng = np.random.default_rng(3)
    scene = rng.normal(0.0, 5.0, size=200)  # scenes vary a lot ...
    a = scene + 1.0 + rng.normal(0.0, 0.1, size=200)  # ... samplers differ by 1
    b = scene
    ci = stats.paired_bootstrap_ci(np.stack([a, b]))
    # the same resample for both rows, so separate calls agree with the joint one
    np.testing.assert_allclose(ci[0], stats.paired_bootstrap_ci(a))
    assert not stats.intervals_separate(ci[0], ci[1])  # marginal intervals overlap
    lo, hi = stats.paired_difference_ci(a, b)
    assert 0.9 < lo < 1.0 < hi < 1.1  # the paired difference is clearly positive


def test_intervals_separate():
    assert stats.intervals_separate([0, 1], [1.5, 2])
    assert stats.intervals_separate([1.5, 2], [0, 1])
    assert not stats.intervals_separate([0, 1], [0.5, 2])
    assert not stats.intervals_separate(None, [0, 1])
    assert not stats.intervals_separate([0, float("nan")], [3, 4])


def test_non_finite_values_give_no_interval_and_bad_shapes_raise():
    ci = stats.paired_bootstrap_ci(np.array([[1.0, np.inf], [1.0, 2.0]]))
    assert np.all(np.isnan(ci[0])) and np.all(np.isfinite(ci[1]))
    with pytest.raises(ValueError, match="shape"):
        stats.paired_bootstrap_ci(np.zeros((1, 1, 1, 1)))
    with pytest.raises(ValueError, match="level"):
        stats.paired_bootstrap_ci([1.0, 2.0], level=1.5)
