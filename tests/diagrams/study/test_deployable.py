"""The deployable study's config, mixture and verdict (its rollouts run in the main job's smoke
run, ``tests/diagrams/experiments/test_cli.py``)."""

import numpy as np
import pytest

from diagrams.disturbances import DisturbanceMixture, ParameterChangeFamily
from diagrams.study.deployable import (
    ARMS,
    DeployableConfig,
    FamilyConfig,
    _safety,
    family_rows,
)
from systems.plants.cartpole import PARAMETER_NAMES


def test_the_default_mixture_is_the_papers_three_masses_and_the_rest_is_held_out():
    config = DeployableConfig()
    config.validate(PARAMETER_NAMES)
    mixture = config.mixture(expert_knows=True)
    assert isinstance(mixture, DisturbanceMixture)
    values = [family.values for _, family in mixture.members]
    assert values == [(("cart_mass", 0.1),), (("cart_mass", 0.2),), (("cart_mass", 0.3),)]
    held_out = [f for f in config.families if f.weight == 0]
    assert len(held_out) >= 3
    assert config.objective.name == "constrained"


def test_a_family_without_values_changes_nothing():
    assert FamilyConfig("nominal", {}).family(True) is None
    family = FamilyConfig("g", {"gravity": 12.0, "cart_mass": 0.5}).family(False)
    assert family == ParameterChangeFamily((("cart_mass", 0.5), ("gravity", 12.0)), False)


@pytest.mark.parametrize(
    "families, match",
    [
        ([FamilyConfig("a", {"cart_mas": 0.1}, 1.0)], "cart_mas"),
        ([FamilyConfig("a", {}, 1.0), FamilyConfig("a", {}, 1.0)], "unique"),
        ([FamilyConfig("a", {"cart_mass": 0.1}, 0.0)], "weight must be > 0"),
        ([FamilyConfig("a", {"cart_mass": 0.1}, -1.0)], r"families\[0\].weight"),
    ],
)
def test_bad_families_name_the_field(families, match):
    with pytest.raises(ValueError, match=match):
        DeployableConfig(families=families).validate(PARAMETER_NAMES)


def _family(deployable: float, expert: float) -> dict:
    arm = {
        "threshold": 1.0,
        "success_rate": 0.0,
        "learner_share": 0.5,
        "context_switches": 0.5,
        "mean_expert_solves": 10.0,
        "failure_rate_upper_bound": 0.1,
    }
    arms = {name: dict(arm) for name in ARMS}
    arms["deployable"]["success_rate"] = deployable
    arms["expert_only"]["success_rate"] = expert
    return {"arms": arms}


def test_the_verdict_is_the_worst_gap_to_the_expert_against_the_tolerance():
    families = {"a": _family(0.99, 1.0), "b": _family(0.97, 0.98)}
    safety = _safety(families, 0.02)
    assert safety["worst_gap"] == pytest.approx(-0.01)
    assert safety["within_tolerance_on_every_family"]
    families["c"] = _family(0.95, 1.0)
    assert not _safety(families, 0.02)["within_tolerance_on_every_family"]
    rows = family_rows(families["c"])
    assert len(rows) == len(ARMS) and rows[-1][2] == "0.950"
    assert np.all([len(row) == 7 for row in rows])
