"""CEM as a pure optimizer on known score functions, and the studies' common random numbers.

``run_cem`` only sees ``score(thresholds, environments)``; here the score is a known function of
the threshold (best at 7) plus an offset drawn from the environment's own seed words, so a
threshold's rank is only meaningful against thresholds scored in the same environments. The
evaluation (``evaluate_thresholds``) and CEM's rollout score (``rollout_score``) run on a pool
whose ``map`` computes real ``RolloutOutcome``s from the specs by a known rule and records the
specs, so which trials each threshold ran is visible.
"""

import math

import numpy as np
import pytest

from diagrams.algorithms.cem import CemConfig, draw_thresholds, run_cem
from diagrams.algorithms.threshold import EVALUATION_TAG, evaluate_thresholds, rollout_score
from diagrams.disturbances import parameter_change
from diagrams.runtime.pool import RolloutOutcome

BEST = 7.0
SEED, STREAM = 11, 5


def offset(environment) -> float:
    """The environment's own reward offset (common to every threshold scored in it)."""
    return float(np.random.default_rng(list(environment)).normal(0.0, 20.0))


def quadratic(threshold: float, environment) -> float:
    """Best at ``BEST``; the offset dwarfs the differences between nearby thresholds."""
    return -((threshold - BEST) ** 2) + offset(environment)


def plateau(threshold: float, environment) -> float:
    """Equal rewards below ``BEST`` (ties), a large loss above it."""
    return (0.0 if threshold < BEST else -100.0) + offset(environment)


class RecordingScore:
    """A ``ScoreFunction`` of known ``reward(threshold, environment)`` and ``success(...)``.

    Records every call's thresholds, environments and outcomes, and every scored pair.
    """

    def __init__(self, reward=quadratic, success=lambda threshold, environment: True) -> None:
        self.reward, self.success = reward, success
        self.calls: list[tuple[list[float], list[tuple], list[dict]]] = []
        self.pairs: list[tuple[float, tuple]] = []

    def __call__(self, thresholds, environments) -> list[dict]:
        environments = [tuple(environment) for environment in environments]
        outcomes = []
        for threshold in thresholds:
            for environment in environments:
                self.pairs.append((threshold, environment))
                outcomes.append(
                    {
                        "threshold": threshold,
                        "reward": self.reward(threshold, environment),
                        "success": bool(self.success(threshold, environment)),
                        "learner_share": 0.5,
                    }
                )
        self.calls.append((list(thresholds), environments, outcomes))
        return outcomes


def config(**changes) -> CemConfig:
    """A small CEM (6 episodes of 10 thresholds in 3 environments) with ``changes``."""
    settings = dict(
        episodes=6,
        rollouts_per_episode=10,
        environments_per_episode=3,
        elite_count=3,
        min_successes=0,
        seed=SEED,
    )
    return CemConfig(**(settings | changes))


def environments_of(cem: CemConfig, episode: int, attempt: int) -> list[tuple]:
    """The environments CEM names for ``attempt`` of ``episode``."""
    return [(cem.seed, STREAM, episode, attempt, e) for e in range(cem.environments_per_episode)]


# -- the refit is to the elite by reward, smoothed ------------------------------------------


@pytest.mark.parametrize(
    "reward, changes",
    [
        (quadratic, {}),
        (plateau, {}),  # ties: the elite is the largest thresholds of the plateau
        (quadratic, {"smoothing": 0.6, "sigma_smoothing": None, "sigma_floor_fraction": 0.5}),
    ],
)
def test_refit_is_the_smoothed_fit_to_the_best_rewards(reward, changes):
    cem = config(**changes)
    score = RecordingScore(reward)
    mu0, sigma0 = 3.0, 4.0
    history = run_cem(score, cem, mu0, sigma0, progress=False, stream=STREAM)
    a = cem.smoothing
    b = a if cem.sigma_smoothing is None else cem.sigma_smoothing
    mu, sigma = mu0, sigma0
    floored = False
    for i, record in enumerate(history["episodes"]):
        thresholds = np.array(record["thresholds"])
        # Each threshold's reward is its mean over the episode's environments, recomputed.
        expected_rewards = [
            np.mean([reward(t, e) for e in environments_of(cem, i, 0)]) for t in thresholds
        ]
        np.testing.assert_allclose(record["rewards"], expected_rewards, rtol=0, atol=1e-12)
        rewards = np.array(record["rewards"])
        ranked = sorted(range(len(thresholds)), key=lambda j: (-rewards[j], -thresholds[j]))
        elite = thresholds[ranked[: cem.elite_count]]
        mu = a * elite.mean() + (1 - a) * mu
        spread = b * elite.std() + (1 - b) * sigma
        sigma = max(spread, cem.sigma_floor_fraction * sigma0, 1e-12)
        floored |= spread < cem.sigma_floor_fraction * sigma0
        assert record["mu"] == pytest.approx(mu, rel=1e-12, abs=1e-12), i
        assert record["sigma"] == pytest.approx(sigma, rel=1e-12, abs=1e-12), i
    assert history["mu"] == record["mu"] and history["sigma"] == record["sigma"]
    if cem.sigma_floor_fraction > 0:
        assert floored  # the floor was reached, so it was checked


def test_plateau_moves_mu_up_to_its_failure_edge():
    history = run_cem(RecordingScore(plateau), config(episodes=8), 3.0, 2.0, progress=False)
    assert 5.5 < history["mu"] < BEST  # climbed the plateau and stayed on it (measured 6.67)


def fails_in_the_first_environment(threshold: float, environment) -> bool:
    """Succeeds everywhere up to ``BEST``; above it, fails in environment 0 of each attempt."""
    return threshold <= BEST or environment[-1] != 0


def learner_steps_outweigh_one_failure(threshold: float, environment) -> float:
    """Ten per unit of threshold, less 60 for a failure: over 3 environments a failure costs
    20 of the mean, which a threshold 2 above ``BEST`` wins back."""
    return 10.0 * threshold - (
        0.0 if fails_in_the_first_environment(threshold, environment) else 60.0
    )


@pytest.mark.parametrize("ranking", ["successes_first", "mean_reward"])
def test_the_ranking_decides_whether_a_failure_can_buy_its_way_into_the_elite(ranking):
    score = RecordingScore(learner_steps_outweigh_one_failure, fails_in_the_first_environment)
    history = run_cem(score, config(ranking=ranking), 5.0, 4.0, progress=False, stream=STREAM)
    failing_elites = 0
    for record in history["episodes"]:
        thresholds, counts = np.array(record["thresholds"]), np.array(record["success_counts"])
        rewards = np.array(record["rewards"])
        order = sorted(range(len(thresholds)), key=lambda j: (-rewards[j], -thresholds[j]))
        elite_by_reward = order[:3]
        failing_elites += sum(counts[j] < 3 for j in elite_by_reward)
    assert failing_elites > 0  # the mean reward alone would have let failures in
    if ranking == "successes_first":
        assert history["mu"] <= BEST  # no elite ever failed, so mu stays on the safe side
    else:
        assert history["mu"] > BEST  # failures bought their way in and mu crossed the edge


def test_elite_order_puts_every_environment_succeeded_before_a_higher_reward():
    from diagrams.algorithms.cem import elite_order

    rewards = np.array([150.0, 206.0, 190.0, 190.0])
    thresholds = np.array([2.0, 9.0, 4.0, 5.0])
    successes = np.array([4, 3, 4, 4])
    assert elite_order(rewards, thresholds, successes).tolist() == [3, 2, 0, 1]
    assert elite_order(rewards, thresholds).tolist() == [1, 3, 2, 0]


# -- every threshold of an attempt is scored in the same environments -----------------------


def test_every_threshold_of_an_episode_is_scored_in_the_same_environments():
    cem = config()
    score = RecordingScore()
    history = run_cem(score, cem, 3.0, 4.0, progress=False, stream=STREAM)
    assert len(score.calls) == cem.episodes  # one attempt each: min_successes is 0
    pairs = iter(score.pairs)
    for i, record in enumerate(history["episodes"]):
        expected = environments_of(cem, i, 0)
        for j, threshold in enumerate(record["thresholds"]):
            seen = [next(pairs) for _ in expected]
            assert [t for t, _ in seen] == [threshold] * len(expected)
            assert [environment for _, environment in seen] == expected, (i, j)
            # The history keeps each threshold's rewards in the environments' order.
            assert record["rollout_rewards"][j] == [quadratic(threshold, e) for e in expected]
    assert next(pairs, None) is None


# -- an attempt with fewer than b_min successes is redrawn ----------------------------------


def test_too_few_successes_redraw_the_episode_in_the_next_attempts_environments():
    cem = config(episodes=3, min_successes=1, max_attempts=3)
    score = RecordingScore(success=lambda threshold, environment: environment[3] >= 1)
    history = run_cem(score, cem, 3.0, 4.0, progress=False, stream=STREAM)
    assert len(score.calls) == 2 * cem.episodes
    mu, sigma = 3.0, 4.0
    for i, record in enumerate(history["episodes"]):
        first, second = score.calls[2 * i], score.calls[2 * i + 1]
        assert record["attempts"] == 2
        assert record["redrawn"] == [first[2]]  # attempt 0's outcomes, all failures
        assert first[1] == environments_of(cem, i, 0)
        assert second[1] == environments_of(cem, i, 1)
        # Fresh draws for the redraw, from the attempt's own seed; the record is attempt 1's.
        for attempt, call in ((0, first), (1, second)):
            rng = np.random.default_rng(np.random.SeedSequence([SEED, STREAM, i, attempt]))
            drawn = draw_thresholds(mu, sigma, cem.rollouts_per_episode, rng)
            np.testing.assert_array_equal(call[0], drawn)
        assert record["thresholds"] == second[0]
        assert record["successes"] == [True] * cem.rollouts_per_episode
        mu, sigma = record["mu"], record["sigma"]


@pytest.mark.parametrize(
    "min_successes, attempts",
    [
        (0, 1),  # nothing required: the first attempt stands
        (10, 1),  # exactly b_min successes (one per threshold, environment 0) is enough
        (11, 3),  # one short: redrawn up to max_attempts, then accepted anyway
    ],
)
def test_success_count_against_b_min_decides_the_attempts(min_successes, attempts):
    cem = config(episodes=2, min_successes=min_successes, max_attempts=3)
    score = RecordingScore(success=lambda threshold, environment: environment[4] == 0)
    history = run_cem(score, cem, 3.0, 4.0, progress=False, stream=STREAM)
    for record in history["episodes"]:
        assert record["attempts"] == attempts
        assert len(record["redrawn"]) == attempts - 1
        assert record["success_counts"] == [1] * cem.rollouts_per_episode


# -- the optimizer finds the optimum --------------------------------------------------------


def test_mu_converges_to_the_best_threshold():
    cem = config(episodes=10)
    history = run_cem(RecordingScore(), cem, 2.0, 3.0, progress=False, stream=STREAM)
    assert history["mu"] == pytest.approx(BEST, abs=0.3)
    assert history["sigma"] < 3.0 / 5  # measured 0.22
    assert abs(history["episodes"][0]["mu"] - BEST) > abs(history["mu"] - BEST)


# -- the evaluation's arms, and CEM's rollouts, share their trials --------------------------


class RecordingPool:
    """A pool (``map(specs)``) whose outcomes follow from the spec by a known rule.

    ``success`` is ``threshold > 1``; ``reward`` is ``100 * threshold`` plus the trial (the
    last seed word); the hand-over delay is a tenth of the trial. Records every spec.
    """

    def __init__(self) -> None:
        self.calls: list[list] = []

    def map(self, specs, desc=None) -> list[RolloutOutcome]:
        """Real ``RolloutOutcome``s of ``specs``, in their order."""
        self.calls.append(list(specs))
        return [
            RolloutOutcome(
                threshold=spec.threshold,
                reward=100.0 * spec.threshold + spec.seed_words[-1],
                success=spec.threshold > 1.0,
                learner_share=min(spec.threshold / 100.0, 1.0),
                disturbance_time=0.5,
                handover_delay=0.1 * spec.seed_words[-1],
                expert_solve_ms=0.0,
            )
            for spec in specs
        ]


def test_evaluation_runs_every_threshold_on_the_same_trials():
    pool = RecordingPool()
    thresholds, trials, seed = [0.5, 2.0, 30.0, 0.0], 5, 424242
    family = parameter_change("cart_mass", 0.1, True)
    results, outcomes = evaluate_thresholds(
        pool, thresholds, trials, family, [0.2, 0.6], 1.5, seed, [False, False, False, True]
    )
    (specs,) = pool.calls
    assert len(specs) == len(outcomes) == len(thresholds) * trials
    for i, threshold in enumerate(thresholds):
        block = specs[i * trials : (i + 1) * trials]
        assert [spec.threshold for spec in block] == [threshold] * trials
        assert [spec.seed_words for spec in block] == [
            (seed, EVALUATION_TAG, trial) for trial in range(trials)
        ]
        assert {(s.disturbance, s.disturbance_time_range, s.duration) for s in block} == {
            (family, (0.2, 0.6), 1.5)
        }
        assert {spec.armed_from_start for spec in block} == {i == 3}
    # The summaries are per threshold, over its own block of trials.
    mean_trial = np.mean(range(trials))
    for result, threshold in zip(results, thresholds, strict=True):
        assert result["threshold"] == threshold and result["trials"] == trials
        assert result["success_rate"] == float(threshold > 1.0)
        assert result["mean_reward"] == pytest.approx(100.0 * threshold + mean_trial, abs=1e-12)
        assert result["median_handover_delay_s"] == pytest.approx(0.1 * mean_trial, abs=1e-12)


def test_cem_rollouts_of_an_attempt_share_its_environments():
    pool = RecordingPool()
    cem = config(episodes=2, rollouts_per_episode=4, environments_per_episode=2, elite_count=2)
    family = parameter_change("cart_mass", 0.2, False)
    score = rollout_score(pool, family, [0.2, 0.6], 1.5)
    history = run_cem(score, cem, 3.0, 1.0, progress=False, stream=STREAM)
    assert len(pool.calls) == cem.episodes
    for i, (specs, record) in enumerate(zip(pool.calls, history["episodes"], strict=True)):
        environments = environments_of(cem, i, 0)
        for j, threshold in enumerate(record["thresholds"]):
            block = specs[j * len(environments) : (j + 1) * len(environments)]
            assert [spec.threshold for spec in block] == [threshold] * len(environments)
            assert [spec.seed_words for spec in block] == environments, (i, j)
            assert {(s.disturbance, s.duration) for s in block} == {(family, 1.5)}
            # The history holds the pool's outcomes of this threshold, environment by environment.
            assert record["rollout_rewards"][j] == [
                100.0 * threshold + environment[-1] for environment in environments
            ]
    assert not math.isnan(history["mu"])
