"""The objectives CEM maximises: the paper's reward passes through; the constrained one binds."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from diagrams.algorithms.objectives import (
    ObjectiveConfig,
    constrained_objective,
    make_objective,
    paper_objective,
)


def _outcome(share: float, success: bool, reward: float = 0.0) -> dict:
    return {"learner_share": share, "success": success, "reward": reward}


def test_paper_objective_is_the_rollouts_own_reward():
    assert paper_objective(_outcome(0.3, True, reward=250.0)) == 250.0
    assert make_objective(ObjectiveConfig()) is paper_objective


def test_constrained_objective_charges_one_over_the_tolerance_per_failure():
    objective = make_objective(ObjectiveConfig(name="constrained", tolerance=0.05))
    assert objective(_outcome(0.7, True)) == pytest.approx(0.7)
    assert objective(_outcome(0.7, False)) == pytest.approx(0.7 - 20.0)


@given(
    shares=st.lists(st.floats(0.0, 1.0), min_size=20, max_size=200),
    tolerance=st.floats(0.005, 0.3),
    data=st.data(),
)
def test_any_threshold_failing_more_than_the_tolerance_scores_below_the_expert(
    shares, tolerance, data
):
    """The expert alone (share 0, no failure) scores 0; a failure rate above the tolerance
    scores below it, whatever the learner's shares."""
    episodes = len(shares)
    failures = data.draw(st.integers(int(tolerance * episodes) + 1, episodes))
    objective = constrained_objective(tolerance)
    outcomes = [_outcome(s, i >= failures) for i, s in enumerate(shares)]
    mean = sum(objective(o) for o in outcomes) / episodes
    assert failures / episodes > tolerance and mean < 0.0


def test_bad_objective_config_names_the_field():
    with pytest.raises(ValueError, match="ObjectiveConfig.name"):
        ObjectiveConfig(name="reward").validate()
    with pytest.raises(ValueError, match="ObjectiveConfig.tolerance"):
        ObjectiveConfig(name="constrained", tolerance=0.0).validate()
