"""The expert recovery study: expert-alone rollouts after a plant change (told, identified
online or neither), and its job.

Real parts throughout: the cart-pole plant and the DDP expert under Drake's Simulator.
"""

import functools
import json
import shutil

import numpy as np
import pytest

from diagrams.algorithms.expert_trials import (
    ExpertWorker,
    fixed_one_iteration_expert,
    make_expert_rollout,
)
from diagrams.algorithms.statistics import clopper_pearson_lower
from diagrams.disturbances import ParameterChangeFamily, PlantParameterChange
from diagrams.experiments import expert_recovery
from diagrams.experiments.expert_recovery import ExpertRecoveryConfig, HandoverConfig
from diagrams.expert_models import ExpertConfig, IdentifiedModel, NominalModel
from diagrams.reports.recovery_report import plot_trial
from diagrams.runtime.pool import RolloutPool, RolloutSpec
from diagrams.tasks.cartpole import CartPoleTask
from systems.control.mpc import MpcConfig

UPRIGHT = np.array([0.05, 0.0, 0.1, 0.0])


def test_the_change_reaches_plant_and_expert_at_t_prime_and_changes_the_trajectory():
    task = CartPoleTask()
    rollout = make_expert_rollout(task, MpcConfig(horizon=20))
    nominal = rollout.run(UPRIGHT, 1.0)
    changed = rollout.run(UPRIGHT, 1.0, PlantParameterChange(0.4, {"cart_mass": 0.2}, True))
    times = nominal.logs["time"]
    before, after = times <= 0.4, times > 0.45
    np.testing.assert_array_equal(nominal.logs["state"][before], changed.logs["state"][before])
    assert not np.allclose(nominal.logs["state"][after], changed.logs["state"][after])
    assert nominal.success and changed.success
    assert changed.solves["restarts"] == 1 and nominal.solves["restarts"] == 0  # told: restarts


def test_a_cart_off_the_rail_ends_the_episode_as_a_failure():
    task = CartPoleTask()
    rollout = make_expert_rollout(task, MpcConfig(horizon=20))
    episode = rollout.run(np.array([2.3, 3.0, 0.0, 0.0]), 1.0)  # heading off the rail
    assert episode.ended_early and not episode.success
    assert episode.logs["time"][-1] < 1.0


def test_the_pool_runs_expert_trials_in_order_and_identically_in_processes():
    factory = functools.partial(make_expert_rollout, CartPoleTask(), MpcConfig(horizon=20))
    family = ParameterChangeFamily((("cart_mass", 0.3),), True)
    specs = [RolloutSpec(0.0, (1, k), family, (0.1, 0.5), 0.6) for k in range(3)]
    with RolloutPool(factory, 1, worker=ExpertWorker) as pool:
        local = pool.map(specs)
    with RolloutPool(factory, 2, worker=ExpertWorker) as pool:
        remote = pool.map(specs)
    assert [o.to_dict() for o in local] == [o.to_dict() for o in remote]
    assert len({o.disturbance_time for o in local}) == 3  # each trial its own t'
    assert "tick_ms" not in local[0].to_dict()  # wall clock stays out of the metrics


def test_clopper_pearson_lower_bounds():
    assert clopper_pearson_lower(200, 200) == pytest.approx(0.05 ** (1 / 200), abs=1e-12)
    assert clopper_pearson_lower(0, 10) == 0.0
    assert clopper_pearson_lower(5, 10) == pytest.approx(0.22244, abs=1e-4)
    assert clopper_pearson_lower(199, 200) < clopper_pearson_lower(200, 200)


@pytest.mark.parametrize(
    "override, field",
    [
        ({"cases": [{"cart_weight": 0.2}]}, "cases[0]"),
        ({"cases": [{"cart_mass": -0.2}]}, "cart_mass"),
        ({"disturbance_time_range": [0.0, 9.0]}, "disturbance_time_range"),
        ({"experts": {}}, "experts"),
        ({"trials": 0}, "trials"),
        ({"handover": HandoverConfig(cases=[{"cart_weight": 0.2}])}, "handover.cases[0]"),
        ({"handover": HandoverConfig(time_range=[0.0, 9.0])}, "handover.time_range"),
    ],
)
def test_bad_settings_name_their_field(override, field):
    config = ExpertRecoveryConfig(**override)
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]")):
        config.validate()


def test_bad_expert_settings_name_the_expert():
    bad = ExpertConfig(mpc=MpcConfig(max_iterations_per_tick=0))
    config = ExpertRecoveryConfig(experts={"mine": bad})
    with pytest.raises(ValueError, match=r"experts\['mine'\].*max_iterations_per_tick"):
        config.validate()
    config = ExpertRecoveryConfig(
        experts={"mine": ExpertConfig(model=IdentifiedModel(model_change_tolerance=-0.5))}
    )
    with pytest.raises(ValueError, match=r"experts\['mine'\].*model_change_tolerance"):
        config.validate()


def test_tiny_job_writes_consistent_deterministic_outputs(tmp_path):
    arguments = ["--config_name", "tiny", "--quiet", "--config_text", "trials: 2"]
    expert_recovery.main(arguments + ["--output", str(tmp_path / "a")])
    metrics = json.loads((tmp_path / "a" / "metrics.json").read_text())
    for name in ("told", "adaptive", "not_told"):
        cases = metrics["experts"][name]["cases"]
        labels = [f"cart_mass {m}" for m in (0.1, 0.2, 0.3)] + [
            "hand-over mid swing-up: cart_mass 0.1"
        ]
        assert [case["case"] for case in cases] == labels
        for case in cases:
            assert case["trials"] == 2
            assert case["successes"] == 2 - len(case["failures"])
            assert case["success_lower_95"] == clopper_pearson_lower(case["successes"], 2)
    assert metrics["experts"]["told"]["cases"][0]["restarts"] >= 2  # one per told change
    for case in (0, 3):  # after a change mid-episode and after a mid-swing-up hand-over
        identified = metrics["experts"]["adaptive"]["cases"][case]["identification"]
        assert identified["settled"] == 2 and 0 < identified["median_s"] < 0.5
    assert "identification" not in metrics["experts"]["not_told"]["cases"][0]
    timings = json.loads((tmp_path / "a" / "timings.json").read_text())
    assert timings["experts"]["adaptive"]["ticks"] > 0
    assert (tmp_path / "a" / "recovery.png").stat().st_size > 0
    assert "cart_mass 0.2" in (tmp_path / "a" / "report.md").read_text()
    (tmp_path / "b").mkdir()
    for name in ("demonstrations.npz", "policy.pt"):  # the hand-over learner: same key, reused
        shutil.copy2(tmp_path / "a" / name, tmp_path / "b" / name)
    expert_recovery.main(arguments + ["--output", str(tmp_path / "b"), "--workers", "2"])
    again = (tmp_path / "b" / "metrics.json").read_bytes()
    assert again == (tmp_path / "a" / "metrics.json").read_bytes()


def test_the_baseline_is_the_paper_real_time_iteration():
    baseline = fixed_one_iteration_expert()
    assert baseline.max_iterations_per_tick == 1
    assert not baseline.restart_on_model_change and not baseline.restart_on_stall


def test_the_trial_figure_reruns_one_spec_with_every_expert(tmp_path):
    experts = {
        "expert": ExpertConfig(MpcConfig(horizon=20)),
        "fixed": ExpertConfig(fixed_one_iteration_expert(), NominalModel()),
    }
    specs = {
        name: RolloutSpec(
            0.0, (5, 0), ParameterChangeFamily((("cart_mass", 0.3),), told), (0.2, 0.4), 1.0
        )
        for name, told in (("expert", True), ("fixed", False))
    }
    shown = plot_trial(experts, CartPoleTask(), specs, "cart_mass 0.3", tmp_path / "trial.png")
    assert set(shown) == {"expert", "fixed"}
    assert (tmp_path / "trial.png").stat().st_size > 0


def test_nobody_tells_the_adaptive_expert_yet_it_recovers_where_the_nominal_one_fails():
    """The same seeded trial, the cart at 0.1 kg from t' on and no one setting the model: the
    nominal expert loses the pole, the identifying one holds it (and its estimate settles)."""
    task = CartPoleTask()
    family = ParameterChangeFamily((("cart_mass", 0.1),), False)
    spec = RolloutSpec(0.0, (0, 0, 1), family, (0.0, 4.0), 4.0)
    outcomes = {}
    for name, model in (("adaptive", IdentifiedModel()), ("nominal", NominalModel())):
        factory = functools.partial(make_expert_rollout, task, ExpertConfig(model=model))
        with RolloutPool(factory, 1, worker=ExpertWorker) as pool:
            outcomes[name] = pool.map([spec])[0]
    assert outcomes["adaptive"].success and not outcomes["nominal"].success
    assert outcomes["adaptive"].identification_time < 0.3
    assert outcomes["nominal"].identification_time is None


def test_the_experts_variant_reads_from_yaml():
    text = "experts: {mine: {model: !IdentifiedModel {model_change_tolerance: 0.05}}}"
    config = expert_recovery.ExpertRecoveryConfig
    from pydrake.common.yaml import yaml_load_typed

    loaded = yaml_load_typed(schema=config, data=text, defaults=config())
    assert loaded.experts["mine"].model == IdentifiedModel(model_change_tolerance=0.05)
    assert isinstance(loaded.experts["told"].model, type(ExpertConfig().model))
