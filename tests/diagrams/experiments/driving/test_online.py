"""The adaptive driving expert: the learner inside it learns from every tick of a drive, and on a
car with other tyres the learning model predicts better than the frozen one."""

import copy
import dataclasses

import numpy as np
import pytest

from diagrams.experiments.driving.data import DrivingDataConfig, collect_driving_data
from diagrams.experiments.driving.online import make_adaptive_expert, prequential_errors, samples
from diagrams.expert_rollout import ExpertRollout
from diagrams.tasks.driving import CONTROL_PERIOD, DrivingTask, driving_mpc_config
from systems.learning.ssgp import SsgpConfig
from systems.plants.bicycle import BicycleParams
from systems.plants.ssgp_bicycle import SsgpBicycleModel


@pytest.fixture(scope="module")
def fitted():
    task = DrivingTask()
    data = collect_driving_data(task, DrivingDataConfig(runs=1, duration=12.0))
    model = SsgpBicycleModel(SsgpConfig(frequencies=30, fit_iterations=20))
    model.fit(data["inputs"], data["accelerations"])
    return model


def _drive(model, learn, seconds=8.0):
    task = DrivingTask(params=dataclasses.replace(BicycleParams(), friction=0.55))
    config = driving_mpc_config()
    if learn:
        expert = make_adaptive_expert(task, model, config=config)
    else:
        expert = task.make_expert(model, config=config)
    rollout = ExpertRollout(task, expert, CONTROL_PERIOD, task.simulator_config())
    episode = rollout.run(task.draw_start(np.random.default_rng(3)), seconds)
    return episode, expert, rollout


def test_the_adaptive_expert_learns_from_every_tick_and_predicts_better(fitted):
    frozen, _, _ = _drive(fitted, learn=False)
    online, _, _ = _drive(fitted, learn=True)
    assert frozen.success and online.success
    scores = {}
    for name, episode in (("frozen", frozen), ("online", online)):
        inputs, outputs = samples(episode.logs["state"], episode.logs["control"])
        errors = prequential_errors(fitted, inputs, outputs, learn=name == "online")
        scores[name] = np.sqrt(np.mean(errors[len(errors) // 2 :] ** 2, axis=0))
    # the lateral dynamics are where the tyres show: the learning model's error is lower there
    assert scores["online"][1] < 0.8 * scores["frozen"][1]
    assert scores["online"][2] < scores["frozen"][2]


def test_the_learner_in_the_loop_adds_a_sample_per_tick(fitted):
    episode, adaptive, rollout = _drive(fitted, learn=True, seconds=1.0)
    assert episode.success
    simulator = rollout.loop.create_simulator(episode.logs["state"][0], None, None)
    simulator.AdvanceTo(1.0)
    context = adaptive.learner.GetMyContextFromRoot(simulator.get_context())
    # ticks at 0, 0.02, ..., 0.98 (the one at 1.0 waits for the next step); the first has no
    # previous tick to difference against
    assert adaptive.learner.samples_added(context) == 49
    # the logged drive's samples, replayed through the model's own updates, are the learner's
    logs = rollout.loop.logs(simulator.get_context())
    inputs, outputs = samples(logs["state"], logs["control"])
    replayed = copy.deepcopy(fitted)
    for row, value in zip(inputs[:49], outputs[:49], strict=True):
        replayed.update(row, value)
    learned = adaptive.learner.get_model_parameters_output_port().Eval(context)
    assert np.max(np.abs(learned - replayed.default_parameters())) < 1e-8


def test_the_adaptive_expert_does_not_restart_on_its_own_updates_nor_touch_the_caller_s_config(
    fitted,
):
    config = driving_mpc_config()
    adaptive = make_adaptive_expert(DrivingTask(), fitted, config=config)
    assert config.restart_on_model_change
    assert not adaptive.expert.config.restart_on_model_change
