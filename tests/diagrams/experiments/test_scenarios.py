"""The shipped named configs load into their jobs' typed configs (no stale or unknown keys)."""

import pytest
from pydrake.common.yaml import yaml_dump_typed

from diagrams.experiments.cartpole_state import CartPoleStateConfig
from diagrams.experiments.expert_recovery import ExpertRecoveryConfig
from diagrams.experiments.imitation import ImitationConfig
from diagrams.experiments.swingup import SwingUpConfig
from diagrams.study.cli import load_config, scenario_names, scenarios_file
from diagrams.vision.config import (
    CartPoleVisionConfig,
    EndToEndLearnerConfig,
    PerceptionLearnerConfig,
)

JOBS = {
    "cartpole_state": CartPoleStateConfig,
    "cartpole_vision": CartPoleVisionConfig,
    "expert_recovery": ExpertRecoveryConfig,
    "imitation": ImitationConfig,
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
        ("policy: {period: 0.01}", "policy.period = 0.01"),
        ("switch: {force_limit: 5.0}", "switch.force_limit = 5.0"),
        ("camera: {period: 0.04}", "camera.period = 0.04"),
    ],
)
def test_the_loop_settings_must_agree_and_the_error_names_each_place(text, named):
    config = load_config(CartPoleVisionConfig, text=text)
    with pytest.raises(ValueError, match="must be one value") as error:
        config.validate()
    assert named in str(error.value) and "mpc." in str(error.value)


def test_the_state_job_checks_its_loop_settings_too():
    config = load_config(CartPoleStateConfig, text="imitation: {mpc: {force_limit: 8.0}}")
    with pytest.raises(ValueError, match="mpc.force_limit = 8.0"):
        config.imitation.validate()
