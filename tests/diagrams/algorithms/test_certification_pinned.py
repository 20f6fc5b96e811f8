"""Certification details no statistical test sees: which trials are armed from t = 0, which seeds
each set uses, and the second-set check on its bound.

``certify`` talks to its pool only through ``map(specs, desc)``; ``RecordingPool`` keeps every
call's ``RolloutSpec``s and answers them by a fixed rule of the spec (no randomness), so each
test states what was asked for and the outcome it must lead to.
"""

import pytest

from diagrams.algorithms.certification import (
    CALIBRATION_TAG,
    CONFIRMATION_TAG,
    CertificationConfig,
    Trials,
    certify,
)
from diagrams.runtime.pool import RolloutOutcome

TRIALS = Trials(None, (0.2, 1.0), 4.0)


class RecordingPool:
    """The pool interface ``certify`` uses: records each ``map`` call's specs; a spec fails
    when ``fails(spec)`` is true."""

    def __init__(self, fails) -> None:
        self.fails = fails
        self.calls: list[list] = []

    def map(self, specs, desc=None) -> list:
        specs = list(specs)
        self.calls.append(specs)
        return [
            RolloutOutcome(
                threshold=spec.threshold,
                reward=0.0,
                success=not self.fails(spec),
                learner_share=0.0,
                disturbance_time=0.5,
                handover_delay=float("nan"),
                expert_solve_ms=0.0,
            )
            for spec in specs
        ]


def _never_fails(spec) -> bool:
    return False


def _the_learner_always_fails(spec) -> bool:
    """Every switched rollout fails, the expert alone (armed at t = 0) never: nothing certifies."""
    return not spec.armed_from_start


def _run(fails, trials=20, confirmation_trials=12, tolerance=0.25, **config):
    """``certify`` of the learned threshold 1 (tolerance 0.25: no failure in 20 calibration
    trials certifies it, p = 0.75^20 < 0.05): ``(pool, result)``."""
    pool = RecordingPool(fails)
    config.setdefault("block_trials", 0)  # one map call per set (the blocks: test_certification)
    settings = CertificationConfig(
        trials=trials, confirmation_trials=confirmation_trials, seed=7, **config
    )
    result = certify(pool, TRIALS, 1.0, settings, tolerance=tolerance)
    return pool, result


def _tag(spec) -> int:
    return spec.seed_words[1]


def test_the_expert_alone_calibration_trials_are_armed_from_t0():
    """The expert-alone calibration run (threshold 0 on the calibration seeds) arms the switch
    at t = 0, so the expert drives the whole episode; the ladder's candidates are armed at t'."""
    pool, result = _run(_never_fails, trials=20, ladder_factors=[0.5, 1.0])
    assert not result["falls_back"]
    expert = [
        call
        for call in pool.calls
        if all(s.threshold == 0.0 and _tag(s) == CALIBRATION_TAG for s in call)
    ]
    assert len(expert) == 1 and len(expert[0]) == 20
    assert all(spec.armed_from_start for spec in expert[0])
    candidates = [
        call for call in pool.calls if call[0].threshold > 0.0 and _tag(call[0]) == CALIBRATION_TAG
    ]
    assert [call[0].threshold for call in candidates] == [0.5, 1.0]
    assert not any(spec.armed_from_start for call in candidates for spec in call)


def test_the_fallback_confirmation_set_is_armed_from_t0():
    """With no candidate certified the choice is the expert alone, and its second fresh set
    runs it armed from t = 0 (threshold 0 armed at t' would still let the learner drive until
    t')."""
    pool, result = _run(_the_learner_always_fails, trials=20, confirmation_trials=12)
    assert result["falls_back"] and result["chosen_threshold"] == 0.0
    confirmation = [call for call in pool.calls if _tag(call[0]) == CONFIRMATION_TAG]
    assert len(confirmation) == 1 and len(confirmation[0]) == 12
    assert all(s.threshold == 0.0 and s.armed_from_start for s in confirmation[0])
    assert result["confirmation"]["failures"] == 0  # the expert alone never fails here


@pytest.mark.parametrize("fails", [_never_fails, _the_learner_always_fails])
def test_the_confirmation_seeds_are_disjoint_from_the_calibration_seeds(fails):
    """Every calibration run (the expert and each candidate) uses the same calibration seeds;
    the second set's seeds are all new, whether the choice is a candidate or the fallback."""
    pool, result = _run(fails, trials=20, confirmation_trials=12, ladder_factors=[0.5, 1.0])
    assert result["falls_back"] == (fails is _the_learner_always_fails)
    *calibration_calls, confirmation_call = pool.calls
    calibration = {spec.seed_words for spec in calibration_calls[0]}
    assert len(calibration) == 20
    assert all({spec.seed_words for spec in call} == calibration for call in calibration_calls)
    confirmation = {spec.seed_words for spec in confirmation_call}
    assert len(confirmation) == 12
    assert confirmation.isdisjoint(calibration)
    assert result["confirmation"]["trials"] == 12


@pytest.mark.parametrize(("failing", "within"), [(1, True), (2, False)])
def test_a_confirmation_rate_exactly_on_the_bound_is_within_it(failing, within):
    """The second-set check is ``rate <= bound``: with no calibration failure the risk (the
    chosen candidate's bound) is the tolerance 0.25, and 1 failure in 4 confirmation trials is
    exactly 0.25 (both exact in binary), which is within the bound; 2 in 4 is not."""

    def fails(spec) -> bool:
        return _tag(spec) == CONFIRMATION_TAG and spec.seed_words[2] < failing

    _, result = _run(fails, trials=20, confirmation_trials=4, ladder_factors=[1.0])
    assert not result["falls_back"] and result["chosen_threshold"] == 1.0
    assert result["failure_rate_bound"] == 0.25
    confirmation = result["confirmation"]
    assert confirmation["failures"] == failing
    assert confirmation["failure_rate"] == failing / 4
    assert confirmation["within_bound"] is within
