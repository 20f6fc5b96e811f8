"""Small, exact statistics used by the experiments: AUROC, interval coverage, start draws."""

import math

import numpy as np


def auroc(negatives: np.ndarray, positives: np.ndarray) -> float:
    """Area under the ROC curve of a score that should be larger on ``positives``.

    The Mann-Whitney U statistic divided by ``len(negatives) * len(positives)``, with ties
    counted one half (average ranks): 1 is perfect separation, 0.5 chance.

    Raises:
        ValueError: either set is empty or holds a nan.
    """
    negatives = np.asarray(negatives, dtype=float).ravel()
    positives = np.asarray(positives, dtype=float).ravel()
    if negatives.size == 0 or positives.size == 0:
        raise ValueError("auroc needs at least one negative and one positive score")
    if np.isnan(negatives).any() or np.isnan(positives).any():
        raise ValueError("auroc scores must not be nan")
    scores = np.concatenate([negatives, positives])
    order = np.argsort(scores, kind="mergesort")
    ranks = np.empty(scores.size)
    sorted_scores = scores[order]
    # Average ranks over ties.
    boundaries = np.flatnonzero(np.diff(sorted_scores)) + 1
    starts = np.concatenate([[0], boundaries])
    ends = np.concatenate([boundaries, [scores.size]])
    for start, end in zip(starts, ends, strict=True):
        ranks[order[start:end]] = 0.5 * (start + end - 1) + 1.0
    positive_rank_sum = ranks[negatives.size :].sum()
    u = positive_rank_sum - positives.size * (positives.size + 1) / 2.0
    return float(u / (negatives.size * positives.size))


def interval_coverage(mean: np.ndarray, variance: np.ndarray, target: np.ndarray) -> float:
    """Share of ``target`` inside the central 95% Gaussian interval ``mean +- 1.96 sigma``."""
    mean, variance, target = (np.asarray(a, dtype=float).ravel() for a in (mean, variance, target))
    return float(np.mean(np.abs(target - mean) <= 1.959963984540054 * np.sqrt(variance)))


def binomial_tail(successes: int, trials: int, probability: float) -> float:
    """``P(X >= successes)`` for ``X ~ Binomial(trials, probability)``, summed exactly."""
    return float(
        sum(
            math.comb(trials, k) * probability**k * (1.0 - probability) ** (trials - k)
            for k in range(successes, trials + 1)
        )
    )


def clopper_pearson_lower(successes: int, trials: int, confidence: float = 0.95) -> float:
    """One-sided Clopper-Pearson lower bound on a success probability.

    The smallest ``p`` whose chance of ``successes`` or more in ``trials`` is at least
    ``1 - confidence``, by bisection on the exact binomial tail (``nan`` without trials).
    """
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must lie in [0, trials], got {successes} of {trials}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    if trials == 0:
        return math.nan
    if successes == 0:
        return 0.0
    low, high = 0.0, successes / trials
    for _ in range(60):  # 2^-60: far below any figure reported
        middle = 0.5 * (low + high)
        if binomial_tail(successes, trials, middle) < 1.0 - confidence:
            low = middle
        else:
            high = middle
    return high


def clopper_pearson_upper(failures: int, trials: int, confidence: float = 0.95) -> float:
    """One-sided Clopper-Pearson upper bound on a failure probability: ``1 -`` the lower bound
    on the success probability of the other ``trials - failures`` (``nan`` without trials)."""
    if not 0 <= failures <= trials:
        raise ValueError(f"failures must lie in [0, trials], got {failures} of {trials}")
    if trials == 0:
        return math.nan
    return 1.0 - clopper_pearson_lower(trials - failures, trials, confidence)


def failure_p_value(failures: int, trials: int, risk: float) -> float:
    """The exact p-value of "the failure rate exceeds ``risk``" after ``failures`` in
    ``trials``: ``P(Binomial(trials, risk) <= failures)``."""
    if not 0 <= failures <= trials:
        raise ValueError(f"failures must lie in [0, trials], got {failures} of {trials}")
    return 1.0 - binomial_tail(failures + 1, trials, risk)


def learn_then_test(
    thresholds: list[float], failures: list[int], trials: int, risk: float, delta: float
) -> int | None:
    """The largest threshold whose failure rate is certified at most ``risk`` (Learn then Test,
    Angelopoulos et al. 2021, with fixed-sequence testing).

    Thresholds are tested from the first (the safest: e.g. the smallest switching threshold) on;
    each null hypothesis "the failure rate exceeds ``risk``" is rejected when its exact binomial
    p-value ``P(Binomial(trials, risk) <= failures)`` is at most ``delta``, and testing stops at
    the first threshold not rejected. With probability at least ``1 - delta`` over the
    calibration rollouts, the chosen threshold's failure rate is at most ``risk``.

    Args:
        thresholds: Candidates, safest first.
        failures: Failures of each candidate in ``trials`` fresh rollouts.
        trials: Rollouts per candidate.
        risk: The failure rate to certify (e.g. the expert's plus a tolerance).
        delta: The allowed probability that the certificate is wrong.

    Returns:
        The index of the chosen threshold, or ``None`` if not even the first is certified.
    """
    if len(thresholds) != len(failures):
        raise ValueError("thresholds and failures must have the same length")
    if not (0 < risk < 1 and 0 < delta < 1):
        raise ValueError(f"risk and delta must lie in (0, 1), got {risk}, {delta}")
    chosen = None
    for index, count in enumerate(failures):
        if failure_p_value(count, trials, risk) > delta:
            break
        chosen = index
    return chosen
