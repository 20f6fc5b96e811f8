"""Exact statistics: AUROC against brute-force pair counting, coverage."""

import numpy as np
import pytest

from diagrams.algorithms.statistics import auroc, interval_coverage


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


def test_clopper_pearson_upper_is_one_minus_the_lower_bound_of_the_successes():
    from diagrams.algorithms.statistics import clopper_pearson_lower, clopper_pearson_upper

    assert clopper_pearson_upper(0, 200) == pytest.approx(1 - 0.05 ** (1 / 200), abs=1e-12)
    assert clopper_pearson_upper(3, 100) == pytest.approx(1 - clopper_pearson_lower(97, 100))
    assert clopper_pearson_upper(10, 10) == 1.0
    with pytest.raises(ValueError, match="failures"):
        clopper_pearson_upper(11, 10)


def test_learn_then_test_stops_at_the_first_threshold_it_cannot_certify():
    from diagrams.algorithms.statistics import learn_then_test

    # 500 trials, risk 0.05: P(Binomial(500, 0.05) <= 12) is about 0.01; <= 25 about 0.55.
    thresholds = [0.1, 1.0, 10.0, 100.0]
    assert learn_then_test(thresholds, [0, 5, 12, 25], 500, 0.05, 0.05) == 2
    assert learn_then_test(thresholds, [0, 40, 0, 0], 500, 0.05, 0.05) == 0  # fixed sequence
    assert learn_then_test(thresholds, [30, 0, 0, 0], 500, 0.05, 0.05) is None
    assert learn_then_test(thresholds, [0, 0, 0, 0], 500, 0.05, 0.05) == 3


def test_learn_then_test_holds_its_guarantee_on_simulated_calibrations():
    from diagrams.algorithms.statistics import learn_then_test

    # Candidates whose true failure rates rise past the risk; over many simulated calibration
    # sets, the chosen threshold's true rate exceeds the risk in at most about delta of them.
    rates = [0.0, 0.02, 0.04, 0.06, 0.1]
    rng = np.random.default_rng(0)
    wrong = 0
    for _ in range(2000):
        failures = [int(rng.binomial(300, rate)) for rate in rates]
        chosen = learn_then_test(list(range(5)), failures, 300, 0.05, 0.1)
        wrong += chosen is not None and rates[chosen] > 0.05
    assert wrong / 2000 <= 0.1 + 0.02
