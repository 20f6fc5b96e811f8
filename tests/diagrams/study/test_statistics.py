"""Exact statistics: AUROC against brute-force pair counting, coverage."""

import numpy as np
import pytest

from diagrams.study.statistics import auroc, interval_coverage


def test_auroc_equals_the_pairwise_probability_with_ties():
    rng = np.random.default_rng(0)
    negatives = rng.integers(0, 5, size=40).astype(float)
    positives = rng.integers(2, 8, size=30).astype(float)
    pairs = (positives[:, None] > negatives[None, :]).mean() + 0.5 * (
        positives[:, None] == negatives[None, :]
    ).mean()
    assert auroc(negatives, positives) == pytest.approx(pairs, abs=1e-12)
    assert auroc([0.0, 1.0], [2.0, 3.0]) == 1.0
    assert auroc([2.0, 3.0], [0.0, 1.0]) == 0.0


def test_auroc_rejects_empty_and_nan():
    with pytest.raises(ValueError, match="at least one"):
        auroc([], [1.0])
    with pytest.raises(ValueError, match="nan"):
        auroc([np.nan], [1.0])


def test_interval_coverage_of_gaussian_samples_is_95_percent():
    rng = np.random.default_rng(1)
    target = rng.normal(2.0, 3.0, size=200_000)
    assert interval_coverage(np.full_like(target, 2.0), np.full_like(target, 9.0), target) == (
        pytest.approx(0.95, abs=0.003)
    )
