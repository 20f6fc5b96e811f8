"""The deployable study's config, mixture and verdict (its rollouts run in the main job's smoke
run, ``tests/diagrams/experiments/test_cli.py``)."""

import numpy as np
import pytest

from diagrams.algorithms.deployable import _safety
from diagrams.algorithms.deployable_config import DeployableConfig, FamilyConfig
from diagrams.algorithms.rules import LOOPS, SWITCH_LOOP, arm_names
from diagrams.disturbances import DisturbanceMixture, ParameterChangeFamily
from diagrams.reports.deployable_report import family_rows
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


@pytest.mark.parametrize("safety_trials", [29, 2.5, -1])
def test_safety_trials_below_the_arms_trials_name_the_field(safety_trials):
    config = DeployableConfig(trials=30, safety_trials=safety_trials)
    with pytest.raises(ValueError, match=r"DeployableConfig.safety_trials .*>= trials \(30\)"):
        config.validate(PARAMETER_NAMES)


def test_the_safety_arms_get_their_own_trial_count_and_the_others_keep_theirs():
    from diagrams.algorithms.deployable import _by_trial_count

    PEER_ARMS, SWITCH_ARMS = arm_names(loop="policy"), arm_names(loop=SWITCH_LOOP)
    same = DeployableConfig(trials=30)
    assert _by_trial_count(PEER_ARMS, same) == [(PEER_ARMS, 30)]
    more = DeployableConfig(trials=30, safety_trials=200)
    groups = _by_trial_count(PEER_ARMS, more) + _by_trial_count(SWITCH_ARMS, more)
    counts = {arm: trials for arms, trials in groups for arm in arms}
    assert sorted(counts) == sorted(PEER_ARMS + SWITCH_ARMS)
    verdict = {arm for arm, trials in counts.items() if trials == 200}
    assert verdict == {"expert_only", "learner_only", "deployable"}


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
    arms = {name: dict(arm) for name in arm_names()}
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
    assert len(rows) == len(arm_names()) and rows[-1][3] == "0.950"
    assert np.all([len(row) == 11 for row in rows])


class _FixedOutcomeWorker:
    """A rollout that always ends the same way (``success`` on the class): which pool ran an
    arm shows in its success rate."""

    success = True

    def __init__(self, factory) -> None:
        pass

    def __call__(self, spec):
        from diagrams.runtime.pool import RolloutOutcome

        return RolloutOutcome(
            threshold=spec.threshold,
            reward=0.0,
            success=self.success,
            learner_share=0.0,
            disturbance_time=0.5,
            handover_delay=float("nan"),
            expert_solve_ms=0.0,
        )


class _FailingWorker(_FixedOutcomeWorker):
    success = False


def _study(pools, **config) -> tuple:
    from diagrams.algorithms.cem import CemConfig
    from diagrams.algorithms.deployable import LoopPools, StudyContext

    config = DeployableConfig(families=[FamilyConfig("m", {"cart_mass": 0.1}, 1.0)], **config)
    context = StudyContext(
        pools=LoopPools(pools=pools),
        cem=CemConfig(),
        start=(1.0, 1.0),
        heldout_signal=np.ones(10),
        paper_thresholds={"m": 5.0},
        expert_knows=True,
        checkpoint=None,
        progress=False,
    )
    return config, context


def _calibrations(config, context) -> dict:
    from diagrams.algorithms.rules import Calibration, RuleInputs, rule

    calibrations = {arm: Calibration(1.0) for arm in arm_names()}
    calibrations["paper_cem"] = rule("paper_cem").calibrate(RuleInputs(config, context, 1.0, {}))
    calibrations["expert_only"] = Calibration(1.0, armed_from_start=True)
    return calibrations


def test_every_arm_runs_in_its_own_loops_pool():
    from diagrams.algorithms.deployable import evaluate_families
    from diagrams.runtime.pool import RolloutPool

    passing = RolloutPool(lambda: None, worker=_FixedOutcomeWorker)
    failing = RolloutPool(lambda: None, worker=_FailingWorker)
    pools = {loop: passing if loop == "policy" else failing for loop in LOOPS}
    config, context = _study(pools, trials=3)
    family = evaluate_families(config, context, _calibrations(config, context))["m"]
    assert family["paper_threshold_is_its_own"] is True
    arms = family["arms"]
    assert {arm for arm in arm_names() if arms[arm]["success_rate"] == 1.0} == set(
        arm_names(loop="policy")
    )
    assert arms["deployable"]["loop"] == config.switch_loop == "forecast"
    assert arms["paper_cem"]["threshold"] == 5.0
    # A job without a loop leaves its rules out.
    config, context = _study({"policy": passing, "forecast": failing}, trials=3)
    arms = evaluate_families(config, context, _calibrations(config, context))["m"]["arms"]
    assert "shielding" not in arms and "lazy" not in arms and "deployable" in arms


class _SeededWorker(_FixedOutcomeWorker):
    """Success depends on the trial's seed words; the learner drives half the steps, and every
    spec is recorded by its arm's threshold."""

    seen: dict = {}

    def __call__(self, spec):
        from diagrams.runtime.pool import RolloutOutcome

        _SeededWorker.seen.setdefault(spec.threshold, []).append(spec.seed_words)
        success = (sum(spec.seed_words) % 3) != 0
        return RolloutOutcome(spec.threshold, 0.0, success, 0.5, 0.5, float("nan"), 0.0)


def test_the_oracle_is_the_learner_alone_on_each_arms_own_trials():
    import math

    from diagrams.algorithms.deployable import evaluate_families
    from diagrams.algorithms.rules import Calibration
    from diagrams.runtime.pool import RolloutPool

    _SeededWorker.seen = {}
    pool = RolloutPool(lambda: None, worker=_SeededWorker)
    config, context = _study({loop: pool for loop in LOOPS}, trials=4, safety_trials=6)
    calibrations = _calibrations(config, context)
    calibrations["deployable"] = Calibration(7.0, armed_from_start=True)
    calibrations["fixed"] = Calibration(3.0)
    calibrations["learner_only"] = Calibration(math.inf)
    family = evaluate_families(config, context, calibrations)["m"]
    seen = _SeededWorker.seen
    assert seen[math.inf] == seen[7.0]  # the oracle's trials are the safety arm's
    assert seen[math.inf][:4] == seen[3.0]  # ... and the first of them the other arms'
    wins = [(sum(words) % 3) != 0 for words in seen[math.inf]]
    arms = family["arms"]
    assert arms["fixed"]["oracle_share"] == pytest.approx(np.mean(wins[:4]))
    assert arms["deployable"]["oracle_share"] == pytest.approx(np.mean(wins))
    assert arms["fixed"]["efficiency"] == pytest.approx(0.5 / np.mean(wins[:4]))
    assert family["oracle_share"] == arms["learner_only"]["oracle_share"]


def test_a_novel_object_family_draws_the_jobs_objects_and_refuses_parameter_values_too():
    from diagrams.disturbances import NovelObjectAppears, NovelObjectFamily
    from systems.perception.novel_object import NovelObjectConfig

    objects = NovelObjectConfig()
    family = FamilyConfig("object", novel_object=True, weight=1.0)
    drawn = family.family(True, objects)
    assert isinstance(drawn, NovelObjectFamily) and drawn.objects is objects
    assert isinstance(drawn.draw(0.5, np.random.default_rng(0)), NovelObjectAppears)
    assert family.description() == {"values": {}, "novel_object": True}
    assert FamilyConfig("m", {"cart_mass": 0.1}).description() == {"values": {"cart_mass": 0.1}}
    with pytest.raises(ValueError, match="novel object"):
        family.family(True)
    mixture = DeployableConfig(families=[family]).mixture(True, objects)
    assert isinstance(mixture.members[0][1], NovelObjectFamily)
    both = FamilyConfig("both", {"cart_mass": 0.1}, 1.0, novel_object=True)
    with pytest.raises(ValueError, match=r"families\[0\]: a family is a novel object"):
        DeployableConfig(families=[both]).validate(PARAMETER_NAMES)


def test_detection_counts_rounding_noise_as_no_detection():
    from diagrams.algorithms.deployable import _detection_entry

    # An exact model's surprise: rounding before and (a little larger) after t'.
    noise = np.array([[1e-11, 3e-11], [2e-11, 2.5e-11], [1e-11, 4e-11]])
    assert _detection_entry(noise)["auroc"] == 0.5
    assert _detection_entry(noise)["median_peak_after"] == 3e-11  # the raw peaks are reported
    real = np.array([[1e-11, 2e4], [2e-11, 3e4], [1e-11, 1e4]])
    assert _detection_entry(real)["auroc"] == 1.0
