"""The rollout pool's bookkeeping: order, and equal specs run once (an outcome depends on its
spec alone), in-process and over worker processes."""

import dataclasses

import pytest

from diagrams.runtime.pool import RolloutOutcome, RolloutPool, RolloutSpec


class CountingWorker:
    """An outcome that records the spec and how many specs this worker ran before it."""

    def __init__(self, factory) -> None:
        self.ran = 0

    def __call__(self, spec) -> RolloutOutcome:
        self.ran += 1
        return RolloutOutcome(
            threshold=spec.threshold,
            reward=float(sum(spec.seed_words)),
            success=True,
            learner_share=float(self.ran),
            disturbance_time=0.5,
            handover_delay=float("nan"),
            expert_solve_ms=0.0,
        )


def _no_diagram() -> None:
    """The factory: this worker builds nothing."""


def _spec(threshold: float, trial: int, armed: bool = False) -> RolloutSpec:
    return RolloutSpec(threshold, (7, trial), None, (0.2, 1.0), 4.0, armed_from_start=armed)


@pytest.mark.parametrize("workers", [1, 2])
def test_equal_specs_run_once_and_every_spec_gets_its_outcome_in_order(workers):
    specs = [_spec(3.0, 0), _spec(5.0, 1), _spec(3.0, 0), _spec(3.0, 0, armed=True)]
    specs += [_spec(5.0, 1), _spec(3.0, 2)]
    with RolloutPool(_no_diagram, workers, worker=CountingWorker) as pool:
        outcomes = pool.map(specs)
    assert [(o.threshold, o.reward) for o in outcomes] == [
        (s.threshold, float(sum(s.seed_words))) for s in specs
    ]
    assert outcomes[2] is outcomes[0] and outcomes[4] is outcomes[1]
    assert outcomes[3] is not outcomes[0]  # armed from the start: another rollout
    if workers == 1:  # one worker ran the four distinct specs, each once
        assert [o.learner_share for o in outcomes] == [1.0, 2.0, 1.0, 3.0, 2.0, 4.0]


def test_a_later_call_reuses_the_outcomes_of_equal_specs_without_probes():
    with RolloutPool(_no_diagram, 1, worker=CountingWorker) as pool:
        first = pool.map([_spec(3.0, 0), _spec(4.0, 0)])
        probed = dataclasses.replace(_spec(3.0, 0), probes=("uncertainty_trace",))
        again = pool.map([_spec(4.0, 0), _spec(3.0, 1), probed])
        once_more = pool.map([probed])
    assert again[0] is first[1]  # the same arm on the same trial: not run again
    assert [o.learner_share for o in again] == [2.0, 3.0, 4.0]
    assert once_more[0].learner_share == 5.0  # outcomes with probes are not kept
