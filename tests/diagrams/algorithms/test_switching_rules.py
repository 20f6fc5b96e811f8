"""The peers' threshold rules: ThriftyDAgger's quantile and split conformal's guarantee."""

import math

import numpy as np
import pytest

from diagrams.algorithms.rules.conformal import episode_scores, split_conformal
from diagrams.algorithms.rules.thrifty import thrifty_quantile


def test_thrifty_quantile_is_the_one_minus_target_rate_quantile_of_finite_values():
    signal = np.concatenate([np.arange(1.0, 101.0), [np.inf, np.nan]])
    assert thrifty_quantile(signal, 0.1) == pytest.approx(np.quantile(np.arange(1, 101), 0.9))
    with pytest.raises(ValueError, match="target_rate"):
        thrifty_quantile(signal, 1.0)


def test_split_conformal_takes_the_finite_sample_rank():
    scores = np.arange(1.0, 20.0)  # 19 scores: ceil(20 * 0.9) = 18th smallest
    assert split_conformal(scores[::-1], 0.1) == 18.0
    assert split_conformal(np.arange(1.0, 6.0), 0.1) == math.inf  # ceil(6 * 0.9) = 6 > 5
    with pytest.raises(ValueError, match="nan"):
        split_conformal(np.array([1.0, np.nan]), 0.1)


def test_split_conformal_covers_fresh_episodes_at_least_one_minus_alpha():
    """Over many calibration sets, a fresh score stays at or below the threshold with
    probability >= 1 - alpha (exchangeable scores), and not far above it."""
    rng = np.random.default_rng(0)
    alpha, n, repeats = 0.1, 30, 4000
    covered = 0
    for _ in range(repeats):
        scores = rng.lognormal(size=n + 1)
        covered += scores[-1] <= split_conformal(scores[:n], alpha)
    rate = covered / repeats
    # Exact coverage is ceil(31 * 0.9) / 31 = 0.9032; 4000 repeats: standard error 0.0047.
    assert 1 - alpha - 0.015 <= rate <= 0.9032 + 0.015


def test_episode_scores_read_only_the_armed_part_and_count_nan_as_a_handover():
    traces = [[[0.0, 50.0], [0.5, 1.0], [1.0, 2.0]], [[0.0, 1.0], [0.5, np.nan]]]
    scores = episode_scores(traces, [0.4, 0.4])
    assert scores[0] == 2.0 and scores[1] == math.inf
