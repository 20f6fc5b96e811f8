"""The switching-rule registry: a rule is one module implementing ``SwitchingRule``; the
deployable study, its tables and its figure read the registry."""

import dataclasses
import sys
import textwrap

import numpy as np
import pytest

import diagrams.algorithms.rules as rules_package
from diagrams.algorithms.cem import CemConfig
from diagrams.algorithms.deployable import LoopPools, StudyContext, evaluate_families
from diagrams.algorithms.deployable_config import DeployableConfig, FamilyConfig
from diagrams.algorithms.rules import (
    LOOPS,
    SWITCH_LOOP,
    Calibration,
    RuleInputs,
    arm_names,
    register,
    rule,
    rules,
    unregister,
)
from diagrams.algorithms.rules import registry as registry_module
from diagrams.reports.deployable_report import family_rows, plot_deployable
from diagrams.runtime.pool import RolloutPool
from tests.diagrams.algorithms.test_deployable import _FixedOutcomeWorker

BUILT_IN = (
    "expert_only",
    "learner_only",
    "fixed",
    "thrifty",
    "thrifty_risk",
    "safedagger",
    "lazy",
    "conformal",
    "paper_cem",
    "shielding",
    "mixture_cem",
    "deployable",
)

TOY_RULE = '''
"""A toy rule: twice the fixed threshold, armed from the start."""

import dataclasses

from diagrams.algorithms.rules.registry import Calibration, register


@dataclasses.dataclass(frozen=True)
class TwiceFixed:
    name: str = "twice_fixed"
    label: str = "twice the fixed threshold"
    order: int = 25
    loop: str = "policy"
    safety_arm: bool = False

    def calibrate(self, inputs):
        return Calibration(2.0 * inputs.config.rules.fixed_threshold, armed_from_start=True)


register(TwiceFixed())
'''


def _context(config: DeployableConfig) -> StudyContext:
    pool = RolloutPool(lambda: None, worker=_FixedOutcomeWorker)
    return StudyContext(
        pools=LoopPools(pools={loop: pool for loop in LOOPS}),
        cem=CemConfig(),
        start=(1.0, 1.0),
        heldout_signal=np.ones(10),
        paper_thresholds={"m": 5.0},
        expert_knows=True,
        checkpoint=None,
        progress=False,
    )


def test_the_built_in_rules_are_the_studys_arms_in_table_order():
    assert arm_names() == BUILT_IN
    assert arm_names(loop=SWITCH_LOOP) == ("mixture_cem", "deployable")
    assert arm_names(safety_arm=True) == ("expert_only", "learner_only", "deployable")
    assert "shielding" not in arm_names(loops={"policy", "forecast"})
    assert len({r.label for r in rules()}) == len(BUILT_IN)


@pytest.fixture
def toy_rule_file(tmp_path, monkeypatch):
    """The toy rule as one new module of the rules package (a folder added to its path), found
    by the registry's discovery; unregistered afterwards."""
    (tmp_path / "twice_fixed.py").write_text(textwrap.dedent(TOY_RULE))
    monkeypatch.setattr(rules_package, "__path__", [*rules_package.__path__, str(tmp_path)])
    monkeypatch.setattr(registry_module, "_DISCOVERED", False)
    yield
    unregister("twice_fixed")
    sys.modules.pop("diagrams.algorithms.rules.twice_fixed", None)


def test_a_new_rule_is_one_file_and_runs_as_an_arm(toy_rule_file, tmp_path):
    toy = rule("twice_fixed")
    assert arm_names()[:4] == ("expert_only", "learner_only", "fixed", "twice_fixed")
    config = DeployableConfig(families=[FamilyConfig("m", {"cart_mass": 0.1}, 1.0)], trials=2)
    context = _context(config)
    calibrations = {r.name: Calibration(1.0) for r in rules()}
    calibrations["paper_cem"] = rule("paper_cem").calibrate(RuleInputs(config, context, 1.0, {}))
    calibrations["twice_fixed"] = toy.calibrate(RuleInputs(config, context, 1.0, {}))
    family = evaluate_families(config, context, calibrations)["m"]
    assert family["arms"]["twice_fixed"]["threshold"] == 2.0 * config.rules.fixed_threshold
    assert family["arms"]["twice_fixed"]["trials"] == 2
    rows = family_rows(family)
    assert [row[0] for row in rows][3] == "twice the fixed threshold"
    metrics = {"families": {"m": family}, "family_order": ["m"], "mixture": []}
    plot_deployable(metrics, tmp_path / "deployable.png")
    assert (tmp_path / "deployable.png").stat().st_size > 0


def test_unregistered_rules_leave_the_arms_and_old_metrics_still_render(toy_rule_file):
    rule("twice_fixed")
    unregister("twice_fixed")
    assert "twice_fixed" not in arm_names()
    arm = {
        "threshold": 1.0,
        "success_rate": 1.0,
        "learner_share": 0.5,
        "context_switches": 0.0,
        "mean_expert_solves": 1.0,
        "failure_rate_upper_bound": 0.1,
    }
    older = {"arms": {name: dict(arm) for name in BUILT_IN[:3]}}  # metrics with fewer arms
    assert [row[0] for row in family_rows(older)] == [r.label for r in rules()][:3]


def test_a_rule_needs_the_protocol_and_a_free_name():
    @dataclasses.dataclass(frozen=True)
    class NoCalibrate:
        name: str = "broken"
        label: str = "broken"
        order: int = 99
        loop: str = "policy"
        safety_arm: bool = False

    with pytest.raises(TypeError, match="SwitchingRule"):
        register(NoCalibrate())
    duplicate = dataclasses.replace(rule("fixed"), label="another fixed")
    with pytest.raises(ValueError, match="'fixed' is registered already"):
        register(duplicate)
    with pytest.raises(KeyError, match="registered"):
        rule("no such rule")


def test_a_per_family_calibration_names_the_family_it_lacks():
    calibration = Calibration(None, family_thresholds={"a": 1.0})
    assert calibration.for_family("a") == 1.0
    with pytest.raises(KeyError, match="'b'"):
        calibration.for_family("b")
