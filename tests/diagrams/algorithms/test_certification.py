"""Certification: fixed-sequence Learn then Test, Clopper-Pearson bounds, the second fresh set.

The statistical guarantee is checked against a rollout whose failure probability is known in
closed form (``KnownRiskWorker``: a threshold ``t`` fails with probability ``t / 100``, the
expert never), run through the real ``RolloutPool`` and seed machinery; the real Simulator
rollouts of ``certify`` are exercised by the main job's smoke run
(``tests/diagrams/experiments/test_cli.py``).
"""

import numpy as np
import pytest

from diagrams.algorithms.certification import CertificationConfig, Trials, certify
from diagrams.runtime.pool import RolloutOutcome, RolloutPool


class KnownRiskWorker:
    """A rollout whose failure probability is ``min(threshold / 100, 1)`` (0 for the expert)."""

    calls = 0

    def __init__(self, factory) -> None:
        self.factory = factory

    def __call__(self, spec) -> RolloutOutcome:
        KnownRiskWorker.calls += 1
        rng = np.random.default_rng(np.random.SeedSequence(list(spec.seed_words)))
        risk = 0.0 if spec.armed_from_start else min(spec.threshold / 100.0, 1.0)
        return RolloutOutcome(
            threshold=spec.threshold,
            reward=0.0,
            success=bool(rng.uniform() >= risk),
            learner_share=0.0,
            disturbance_time=0.5,
            handover_delay=float("nan"),
            expert_solve_ms=0.0,
        )


TRIALS = Trials(None, (0.2, 1.0), 4.0)


def _certify(learned: float, seed: int, trials: int = 300, **config):
    pool = RolloutPool(lambda: None, workers=1, worker=KnownRiskWorker)
    settings = CertificationConfig(trials=trials, confirmation_trials=trials, seed=seed, **config)
    return certify(pool, TRIALS, learned, settings, tolerance=0.02)


def test_chooses_the_largest_candidate_of_the_certified_prefix():
    result = _certify(learned=0.1, seed=0, ladder_factors=[0.1, 0.5, 1.0, 100.0])
    assert result["risk"] == pytest.approx(0.02) and result["expert_failures"] == 0
    # True risks 0.01%, 0.05%, 0.1% are certified below 2%; 10% is not.
    assert result["chosen_threshold"] == pytest.approx(0.1)
    assert not result["falls_back"]
    certified = [c["p_value"] <= result["delta"] for c in result["candidates"]]
    assert certified == [True, True, True, False]
    assert result["chosen"]["failure_rate_upper_bound"] <= result["risk"]
    assert result["failure_rate_bound"] == result["risk"]


def test_testing_stops_at_the_first_candidate_not_certified():
    KnownRiskWorker.calls = 0
    result = _certify(learned=10.0, seed=1, trials=200, ladder_factors=[1.0, 0.001, 2.0, 4.0])
    # Ladder 0.01, 10, 20, 40: 10% fails its test, so 20 and 40 never run.
    assert [c["threshold"] for c in result["candidates"]] == pytest.approx([0.01, 10.0])
    # The expert, 0.01 (all 200), 10 until its failures ruled it out, the confirmation.
    rejected = result["candidates"][1]
    assert rejected["trials"] < 200 and rejected["trials"] % 10 == 0
    assert KnownRiskWorker.calls == 200 * 2 + rejected["trials"] + 200
    assert result["chosen_threshold"] == pytest.approx(0.01)


@pytest.mark.parametrize("seed", [3, 4])
def test_stopping_a_rejected_candidate_early_keeps_the_verdict(seed):
    ladder = [0.5, 1.0, 2.0, 3.0]  # true risks 0.5% .. 3% against a certified 2%
    whole = _certify(learned=1.0, seed=seed, trials=200, ladder_factors=ladder, block_trials=0)
    KnownRiskWorker.calls = 0
    blocks = _certify(learned=1.0, seed=seed, trials=200, ladder_factors=ladder, block_trials=7)
    assert blocks["chosen_threshold"] == whole["chosen_threshold"]
    assert blocks["chosen"] == whole["chosen"]
    assert len(blocks["candidates"]) == len(whole["candidates"])
    for stopped, full in zip(blocks["candidates"], whole["candidates"], strict=True):
        certified = full["p_value"] <= whole["delta"]
        assert (stopped["p_value"] <= blocks["delta"]) == certified
        # A certified candidate ran every trial; a rejected one stopped at its verdict.
        assert stopped["trials"] == 200 if certified else stopped["trials"] <= 200
        assert stopped["failures"] <= full["failures"]


def test_nothing_certified_falls_back_to_the_expert_alone():
    result = _certify(learned=30.0, seed=2, trials=100, ladder_factors=[1.0, 2.0])
    assert result["falls_back"] and result["chosen_threshold"] == 0.0
    assert result["learned"]["failure_rate_upper_bound"] > 0.25
    assert result["failure_rate_bound"] == result["chosen"]["failure_rate_upper_bound"] > 0
    assert result["confirmation"]["failures"] == 0 and result["confirmation"]["within_bound"]


def test_the_certificate_holds_with_probability_at_least_one_minus_delta():
    """Over independent calibrations the chosen threshold's true failure rate (known here)
    exceeds the certified risk in at most about delta of them."""
    ladder = [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]  # true risks 0.5% .. 3%, certified risk 2%
    repeats, wrong = 60, 0
    for seed in range(repeats):
        result = _certify(learned=1.0, seed=100 + seed, trials=200, ladder_factors=ladder)
        wrong += result["chosen_threshold"] / 100.0 > result["risk"] + 1e-12
        confirmation = result["confirmation"]
        assert confirmation["within_bound"] == (
            confirmation["failure_rate"] <= result["failure_rate_bound"]
        )
    # 60 repeats: a 5% rate would give 3 on average; 6 or more has probability below 0.07.
    assert wrong <= 6


def test_bad_certification_config_names_the_field():
    with pytest.raises(ValueError, match="ladder_factors"):
        CertificationConfig(ladder_factors=[]).validate()
    with pytest.raises(ValueError, match="delta"):
        CertificationConfig(delta=1.5).validate()
    with pytest.raises(ValueError, match="block_trials"):
        CertificationConfig(block_trials=-1).validate()


@pytest.mark.parametrize(
    ("job", "name"),
    [
        ("cartpole_state", "default"),
        ("cartpole_state", "full"),
        ("cartpole_state", "deployable_full"),
        ("cartpole_vision", "default"),
    ],
)
def test_the_shipped_configs_calibrate_on_enough_trials_to_certify(job, name):
    """With no failure at all, the calibration set must reject "the failure rate exceeds the
    tolerance" at ``delta``; with fewer trials every threshold falls back to the expert."""
    from diagrams.algorithms.statistics import failure_p_value
    from diagrams.experiments.cartpole_state import CartPoleStateConfig
    from diagrams.experiments.vision.config import CartPoleVisionConfig
    from diagrams.runtime.cli import load_config, scenarios_file

    schema = {"cartpole_state": CartPoleStateConfig, "cartpole_vision": CartPoleVisionConfig}[job]
    deployable = load_config(schema, scenarios_file(job), name).deployable
    tolerance = deployable.objective.tolerance
    certification = deployable.certification
    assert failure_p_value(0, certification.trials, tolerance) <= certification.delta
