"""Demonstrations and cloning for any task through the jobs' own stages: the pendulum and the
rally car (from its state, the learner steering) need no edit to a generic module."""

import numpy as np
import pytest
import torch

from diagrams.imitation.cloning import (
    ImitationConfig,
    NetworkConfig,
    demonstrations_stage,
    training_stage,
)
from diagrams.imitation.demonstrations import DemonstrationConfig, collect_demonstrations
from diagrams.tasks.cartpole import CartPoleTask
from diagrams.tasks.driving import DrivingTask, driving_mpc_config
from diagrams.tasks.pendulum import PendulumTask, pendulum_mpc_config
from systems.control.mpc import MpcConfig
from systems.learning import TrainingConfig, mc_predict

SMALL_LEARNER = ImitationConfig(
    network=NetworkConfig(hidden_sizes=[16]),
    training=TrainingConfig(max_epochs=2, patience=2),
    training_threads=1,
)


def _prediction_shape(model, inputs: int) -> tuple[int, ...]:
    """The shape of the model's predicted mean control for one observation of ``inputs``."""
    return tuple(mc_predict(model, torch.zeros(1, inputs), 4).mean.shape)


def _observation_box_output(task, state: np.ndarray) -> np.ndarray:
    box = task.make_state_observation()
    context = box.CreateDefaultContext()
    box.GetInputPort("state").FixValue(context, state)
    return box.GetOutputPort("observation").Eval(context)


@pytest.mark.parametrize(
    "task, state",
    [
        (CartPoleTask(), np.array([0.3, -0.2, 2.5, 1.0])),
        (PendulumTask(), np.array([1.2, -0.7])),
        (DrivingTask(), np.array([3.0, -1.0, 0.4, 5.0, 0.1, -0.2])),
    ],
    ids=lambda value: getattr(value, "name", ""),
)
def test_a_tasks_observation_of_states_is_its_observation_box(task, state):
    np.testing.assert_allclose(
        task.observe(state[None, :])[0], _observation_box_output(task, state)
    )


def test_the_pendulum_demonstrations_and_learner_through_the_jobs_stages(tmp_path):
    task = PendulumTask()
    config = DemonstrationConfig(episodes=2, duration=2.0, noise_std_max=3.0, seed=4)
    loop = (pendulum_mpc_config(), task.simulator_config())
    path = tmp_path / "demonstrations.npz"
    demonstrations = demonstrations_stage(task, config, loop, path, True, False)
    assert demonstrations.observations.shape == (200, 3)
    assert demonstrations.controls.shape == (200, 1)
    np.testing.assert_allclose(demonstrations.observations, task.observe(demonstrations.states))
    assert np.all(np.abs(demonstrations.controls) <= task.torque_limit)
    again = demonstrations_stage(task, config, loop, path, True, False)  # read back by its key
    np.testing.assert_array_equal(again.controls, demonstrations.controls)
    model, summary = training_stage(SMALL_LEARNER, demonstrations, tmp_path / "p.pt", True, False)
    assert summary["num_train"] + summary["num_validation"] == 200
    assert _prediction_shape(model, 3) == (1, 1)


def test_the_rally_car_learner_steers_from_its_state_through_the_same_path(tmp_path):
    task = DrivingTask()
    config = DemonstrationConfig(episodes=1, duration=2.0, noise_std_max=2.0, seed=1)
    mpc = driving_mpc_config(horizon=30)
    demonstrations = demonstrations_stage(
        task, config, (mpc, task.simulator_config()), tmp_path / "d.npz", True, False
    )
    assert demonstrations.states.shape == (100, 6)
    assert demonstrations.observations.shape == (100, 7)
    assert demonstrations.controls.shape == (100, 2)  # the expert labels both controls
    assert task.is_success(demonstrations.states[-1])  # a few seconds on the track
    learner = ImitationConfig(**{**SMALL_LEARNER.__dict__, "learned_controls": [0]})
    learner.validate(task.num_controls)
    model, _ = training_stage(learner, demonstrations, tmp_path / "p.pt", True, False)
    assert _prediction_shape(model, 7) == (1, 1)  # steering only


def test_the_noise_follows_the_tasks_units_and_the_labels_stay_the_experts():
    """The car's demonstration noise is on the steering alone (its scale is zero on the
    throttle): the executed throttle is the expert's label, and the seed decides the data."""
    task = DrivingTask()
    config = DemonstrationConfig(episodes=1, duration=1.0, noise_std_max=2.0, seed=2)
    mpc = driving_mpc_config(horizon=30)
    first = collect_demonstrations(task, config, mpc, progress=False)
    again = collect_demonstrations(task, config, mpc, progress=False)
    np.testing.assert_array_equal(first.states, again.states)
    assert task.demonstration_noise_scale[1] == 0.0 < task.demonstration_noise_scale[0]


def test_learned_controls_outside_the_task_are_named():
    with pytest.raises(ValueError, match=r"learned_controls names control 2; the task has 2"):
        ImitationConfig(learned_controls=[2]).validate(2)
    with pytest.raises(ValueError, match="repeats"):
        ImitationConfig(learned_controls=[0, 0]).validate(2)
    with pytest.raises(ValueError, match="noise_std_max"):
        collect_demonstrations(
            CartPoleTask(), DemonstrationConfig(noise_std_max=-1.0), MpcConfig(), progress=False
        )
