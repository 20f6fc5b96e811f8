"""Expert demonstrations: labels are the expert's own commands, DART noise is applied, files."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

from diagrams.imitation.demonstrations import (
    DemonstrationConfig,
    collect_demonstrations,
    demonstration_config_from_yaml,
    load_demonstrations,
    save_demonstrations,
)
from diagrams.tasks.cartpole import CartPoleDemonstrationStarts, CartPoleTask, state_to_observation
from systems.control.dart_noise import DartNoise
from systems.control.mpc import MpcConfig

SMALL = DemonstrationConfig(episodes=2, duration=2.0, noise_std_max=3.0, seed=5)


@pytest.fixture(scope="module")
def demonstrations():
    return collect_demonstrations(CartPoleTask(), SMALL, MpcConfig(), progress=False)


def test_samples_pair_observation_at_tk_with_the_expert_command(demonstrations):
    assert len(demonstrations) == 2 * 100
    np.testing.assert_allclose(
        demonstrations.observations, state_to_observation(demonstrations.states)
    )
    assert np.all(np.abs(demonstrations.controls) <= 10.0)
    # Each episode's first sample is its start state at t = 0.
    starts = demonstrations.states[demonstrations.times == 0.0]
    assert starts.shape == (2, 4)


def test_executed_force_differs_from_the_label(demonstrations):
    # Re-simulate the plant step by step with the labels: with DART noise the recorded next
    # state is NOT what the label alone would give (the executed force was perturbed).
    from systems.plants.cartpole import CartPoleParams, cartpole_dynamics

    parameters = CartPoleParams().as_vector()
    episode = demonstrations.episodes == 0
    states, labels = demonstrations.states[episode], demonstrations.controls[episode, 0]
    predicted = states[:-1] + 0.02 * cartpole_dynamics(states[:-1].T, labels[:-1], parameters).T
    mismatch = np.abs(predicted[:, 1] - states[1:, 1])  # xdot carries the force
    assert np.median(mismatch) > 1e-3


def test_same_seed_same_data_for_any_worker_count(demonstrations):
    again = collect_demonstrations(CartPoleTask(), SMALL, MpcConfig(), progress=False, workers=2)
    np.testing.assert_array_equal(again.controls, demonstrations.controls)
    np.testing.assert_array_equal(again.states, demonstrations.states)


def test_npz_round_trip_keeps_config_and_seed(demonstrations, tmp_path):
    path = save_demonstrations(tmp_path / "demos.npz", demonstrations)
    loaded = load_demonstrations(path)
    np.testing.assert_array_equal(loaded.observations, demonstrations.observations)
    assert demonstration_config_from_yaml(loaded.config_yaml).demonstrations.seed == 5
    assert [p.name for p in tmp_path.iterdir()] == ["demos.npz"]  # no temp file left
    np.savez(tmp_path / "other.npz", a=np.zeros(2))
    with pytest.raises(ValueError, match="missing"):
        load_demonstrations(tmp_path / "other.npz")


def test_dart_noise_is_seeded_zero_mean_and_clipped():
    builder = DiagramBuilder()
    source = builder.AddSystem(ConstantVectorSource([9.0]))
    noise = builder.AddSystem(DartNoise(0.02, 2.0, 10.0))
    builder.Connect(source.get_output_port(), noise.get_input_port(0))
    log = LogVectorOutput(noise.get_output_port(0), builder, 0.02)
    diagram = builder.Build()

    def run(seed):
        simulator = Simulator(diagram)
        noise.set_noise(
            noise.GetMyMutableContextFromRoot(simulator.get_mutable_context()), 2.0, seed
        )
        simulator.AdvanceTo(20.0)
        return log.FindLog(simulator.get_context()).data()[0][1:]

    first, again, other = run(1), run(1), run(2)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
    assert first.max() == 10.0  # 9 + noise is clipped at the force limit
    unclipped = first[first < 10.0]
    assert np.mean(first) < 9.0 and unclipped.min() < 7.0


def test_bad_demonstration_config_raises_naming_the_field():
    with pytest.raises(ValueError, match="episodes"):
        collect_demonstrations(CartPoleTask(), DemonstrationConfig(episodes=0), MpcConfig())
    with pytest.raises(ValueError, match="CartPoleDemonstrationStarts.hanging_fraction"):
        CartPoleTask(demonstration_starts=CartPoleDemonstrationStarts(hanging_fraction=1.5))
