"""Typed result records: the names the studies write are the names the reports read."""

import dataclasses
import json
import math

from diagrams.algorithms.records import (
    ArmSummary,
    CemSummary,
    DeployableArm,
    SafetyVerdict,
    ScenarioArm,
)


def _fields(record_type) -> set[str]:
    return {field.name for field in dataclasses.fields(record_type)}


def test_a_record_round_trips_and_reads_older_or_richer_json():
    arm = DeployableArm(0.5, 20, 1, 0.95, 0.4, 0.8, 12.0, None, 0.22)
    assert DeployableArm.from_json(arm.to_json()) == arm
    older = {"threshold": 2.0, "success_rate": 1.0, "written_later": "ignored"}
    read = ScenarioArm.from_json(older)
    assert read.threshold == 2.0 and read.learner_share is None
    assert CemSummary.from_json(None) == CemSummary()


def test_the_parts_of_a_summary_are_its_own_figures():
    summary = ArmSummary(math.inf, 4, 0.75, 0.5, 10.0, 1, 0.5, 0.5, 3.0, 0.1, 2.0)
    assert ScenarioArm.of(summary).success_rate == 0.75
    extra = {"failure_rate_upper_bound": 0.6, "oracle_share": 0.8, "efficiency": 0.625}
    deployable = DeployableArm.of(summary, **extra, loop="policy")
    assert deployable.failure_rate_upper_bound == 0.6 and deployable.trials == 4
    assert deployable.efficiency == 0.625 and deployable.loop == "policy"
    assert _fields(ScenarioArm) < _fields(ArmSummary)
    assert _fields(DeployableArm) - _fields(ArmSummary) == {*extra, "loop"}


def test_the_main_jobs_metrics_hold_exactly_the_records_names(tiny_state_run):
    output, _ = tiny_state_run
    metrics = json.loads((output / "metrics.json").read_text())
    for scenario in metrics["scenarios"].values():
        assert set(scenario["cem"]) == _fields(CemSummary)
        arms = scenario["arms"]
        for name in ("learned", "learner_only", "expert_only", "sweep_best"):
            assert set(arms[name]) == _fields(ScenarioArm), name
        for grid in arms["grid"]["per_threshold"]:
            assert set(grid) == _fields(ScenarioArm)
    deployable = metrics["deployable"]
    assert set(deployable["cem"]) == _fields(CemSummary)
    assert set(deployable["safety"]) == _fields(SafetyVerdict)
    for family in deployable["families"].values():
        for arm in family["arms"].values():
            assert set(arm) == _fields(DeployableArm)
