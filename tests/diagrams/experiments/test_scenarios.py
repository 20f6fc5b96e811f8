"""The shipped named configs load into their jobs' typed configs (no stale or unknown keys)."""

import pytest
from pydrake.common.yaml import yaml_dump_typed

from diagrams.experiments.cartpole_state import CartPoleStateConfig
from diagrams.experiments.expert_recovery import ExpertRecoveryConfig
from diagrams.experiments.imitation import ImitationJobConfig
from diagrams.experiments.swingup import SwingUpConfig
from diagrams.experiments.vision.config import (
    CartPoleVisionConfig,
    EndToEndLearnerConfig,
    PerceptionLearnerConfig,
)
from diagrams.runtime.cli import load_config, scenario_names, scenarios_file

JOBS = {
    "cartpole_state": CartPoleStateConfig,
    "cartpole_vision": CartPoleVisionConfig,
    "expert_recovery": ExpertRecoveryConfig,
    "imitation": ImitationJobConfig,
    "swingup": SwingUpConfig,
}


def _names(job: str) -> list[str]:
    return scenario_names(job)


@pytest.mark.parametrize("job", sorted(JOBS))
def test_every_job_ships_default_and_tiny(job):
    assert {"default", "tiny"} <= set(_names(job))


@pytest.mark.parametrize("job, name", [(job, name) for job in sorted(JOBS) for name in _names(job)])
def test_every_named_config_loads(job, name):
    config = load_config(JOBS[job], scenarios_file(job), name)
    assert isinstance(config, JOBS[job])
    if name == "default":
        # The default entry is the embedded defaults (compared as YAML: Drake's configs have
        # no equality).
        assert yaml_dump_typed(config) == yaml_dump_typed(JOBS[job]())


def test_a_named_config_overrides_only_what_it_names():
    tiny = load_config(CartPoleStateConfig, scenarios_file("cartpole_state"), "tiny")
    assert tiny.cem.episodes == 2 and tiny.imitation.network.hidden_sizes == [16, 16]
    assert tiny.cem.smoothing == CartPoleStateConfig().cem.smoothing


def test_an_unknown_key_is_an_error_naming_it(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("tiny: {cem: {episode_count: 3}}\n")
    with pytest.raises(RuntimeError, match="episode_count"):
        load_config(CartPoleStateConfig, path, "tiny")


def test_text_overrides_apply_last():
    config = load_config(
        CartPoleStateConfig, scenarios_file("cartpole_state"), "tiny", "cem: {episodes: 5}"
    )
    assert config.cem.episodes == 5 and config.workers == 1


def test_a_variant_is_chosen_by_its_tag_and_merges_with_the_named_config():
    path = scenarios_file("cartpole_vision")
    tiny = load_config(CartPoleVisionConfig, path, "tiny")
    assert isinstance(tiny.learner, PerceptionLearnerConfig) and tiny.learner.ensemble_size == 2
    text = "learner: !EndToEndLearnerConfig {dagger_rounds: 2}"
    other = load_config(CartPoleVisionConfig, path, "tiny_end_to_end", text)
    assert isinstance(other.learner, EndToEndLearnerConfig)
    assert other.learner.dagger_rounds == 2 and other.learner.network.channels == [4, 8, 8]
    other.validate()


def test_a_learner_without_a_state_estimate_cannot_switch_on_the_state():
    config = load_config(CartPoleVisionConfig, text="learner: !EndToEndLearnerConfig {}")
    with pytest.raises(ValueError, match="policy.uncertainty_of"):
        config.validate()


@pytest.mark.parametrize(
    "text, named",
    [
        ("policy: {period: 0.01}", "policy.period is 0.01"),
        ("switch: {force_limit: 5.0}", "switch.force_limit is 5.0"),
        ("camera: {period: 0.04}", "camera.period is 0.04"),
    ],
)
def test_a_box_copy_of_a_loop_setting_is_refused_and_the_error_names_both_places(text, named):
    config = load_config(CartPoleVisionConfig, text=text)
    with pytest.raises(ValueError, match="declares it once") as error:
        config.validate()
    message = str(error.value)
    assert named in message
    assert "control_period" in message or "plant.force_limit" in message


LOOP_BOXES = {  # schema -> (the boxes that take the period, those that take the force limit)
    CartPoleVisionConfig: ({"mpc", "policy", "switch", "camera"}, {"mpc", "policy", "switch"}),
    CartPoleStateConfig: ({"mpc", "policy", "switch"}, {"mpc", "policy", "switch"}),
    ImitationJobConfig: ({"mpc", "policy"}, {"mpc", "policy"}),
    SwingUpConfig: ({"mpc"}, {"mpc"}),
}


@pytest.mark.parametrize("schema", list(LOOP_BOXES), ids=lambda schema: schema.__name__)
def test_the_loop_is_declared_once_and_every_box_takes_it(schema):
    period_boxes, limit_boxes = LOOP_BOXES[schema]
    loop = "{control_period: 0.025, plant: {force_limit: 7.5}}"
    config = load_config(schema, text=loop)
    config.validate()
    for box in period_boxes:
        assert getattr(config, box).period == 0.025, box
    for box in limit_boxes:
        assert getattr(config, box).force_limit == 7.5, box


def test_every_recovery_expert_takes_the_loop_settings():
    config = load_config(
        ExpertRecoveryConfig, text="control_period: 0.025\nplant: {force_limit: 7.5}"
    )
    config.validate()
    assert set(config.experts) == {"told", "adaptive", "not_told"}
    for expert in config.experts.values():
        assert (expert.mpc.period, expert.mpc.force_limit) == (0.025, 7.5)


def test_the_state_job_refuses_a_second_declaration_in_its_expert():
    config = load_config(CartPoleStateConfig, text="mpc: {force_limit: 8.0}")
    with pytest.raises(ValueError, match="mpc.force_limit is 8.0"):
        config.validate()


@pytest.mark.parametrize(
    "schema, text, named",
    [
        (CartPoleStateConfig, "evaluation: {trials: 0}", "ThresholdEvaluationConfig.trials"),
        (
            CartPoleStateConfig,
            "evaluation: {grid: [1.0, -2.0]}",
            "ThresholdEvaluationConfig.grid[1]",
        ),
        (
            CartPoleStateConfig,
            "imitation: {network: {hidden_sizes: [16, 0]}}",
            "NetworkConfig.hidden_sizes[1]",
        ),
        (
            ImitationJobConfig,
            "evaluation: {disturbance_time_range: [2.0, 1.0]}",
            "ImitationEvaluationConfig.disturbance_time_range",
        ),
        (
            CartPoleStateConfig,
            "imitation: {training: {batch_size: 0}}",
            "TrainingConfig.batch_size",
        ),
        (
            CartPoleStateConfig,
            "imitation: {demonstrations: {noise_std_max: -1.0}}",
            "DemonstrationConfig.noise_std_max",
        ),
        (
            CartPoleStateConfig,
            "deployable: {families: [{label: a, values: {cart_mass: 0.1}, weight: -1.0}]}",
            "DeployableConfig.families[0].weight",
        ),
        (
            CartPoleStateConfig,
            "deployable: {rules: {conformal_alpha: 1.0}}",
            "SwitchingRulesConfig.conformal_alpha",
        ),
        (CartPoleVisionConfig, "checks: {auroc_runs: 1}", "VisionEvaluationConfig.auroc_runs"),
        (
            CartPoleVisionConfig,
            "learner: !PerceptionLearnerConfig {network: {hidden: 0}}",
            "PerceptionLearnerConfig.network.hidden",
        ),
        (
            CartPoleVisionConfig,
            "learner: !EndToEndLearnerConfig {network: {channels: []}}",
            "EndToEndLearnerConfig.network.channels",
        ),
        (
            CartPoleVisionConfig,
            "plant: {pole_half_length: -1.0}",
            "CartPoleParams.pole_half_length",
        ),
        (SwingUpConfig, "duration: 0.0", "SwingUpConfig.duration"),
    ],
)
def test_a_bad_value_anywhere_in_a_job_tree_is_an_error_naming_its_class_and_field(
    schema, text, named
):
    config = load_config(schema, text=text)
    with pytest.raises(ValueError) as error:
        config.validate()
    assert named in str(error.value)
