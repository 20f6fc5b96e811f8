"""A loop where the learner supplies some of the controls and the expert the rest: the rally
car under a Simulator, the learner steering and the SSGP-free MPC-DDP expert (the true bicycle
with the track cost) driving the throttle, then taking over."""

import math

import numpy as np
import pytest
import torch

from diagrams.hybrid import MakeHybridRollout
from diagrams.tasks.driving import DrivingTask, driving_mpc_config
from systems.learning import BayesianMLP
from systems.policy import PolicyConfig
from systems.switch import EXPERT, LEARNER, SwitchConfig

STEERING = 0.2
"""The learner's steering command (its network's output bias; every weight of its last layer
is zero, so every dropout sample agrees)."""


def _steering_network(inputs: int) -> BayesianMLP:
    network = BayesianMLP(inputs, 1, hidden_sizes=(8,))
    with torch.no_grad():
        network.output.layer.weight.zero_()
        network.output.layer.bias.copy_(torch.tensor([STEERING, -6.0]))
    return network.eval()


@pytest.fixture(scope="module")
def car_rollout():
    task = DrivingTask()
    mpc = driving_mpc_config(horizon=30)
    policy = PolicyConfig(period=mpc.period, num_samples=4, force_limit=1.0, control_scale=[0.1])
    switch = SwitchConfig(period=mpc.period, force_limit=1.0)
    rollout = MakeHybridRollout(
        task, _steering_network(7), policy, mpc, switch, learned_controls=[0]
    )
    return task, rollout


def test_the_learner_steers_and_the_expert_drives_the_throttle(car_rollout):
    task, rollout = car_rollout
    start = task.draw_start(np.random.default_rng(3))
    result = rollout.run(start, 2.0, threshold=math.inf)
    controls, mode = result.logs["control"], result.logs["mode"]
    assert controls.shape == (100, 2) and np.all(mode == LEARNER)
    np.testing.assert_allclose(controls[:, 0], STEERING, atol=1e-6)  # the learner's steering
    assert np.ptp(controls[:, 1]) > 0.05  # the expert's throttle, replanned every tick
    assert result.expert_solves >= 100  # the expert solves throughout: it supplies the throttle
    # The policy's uncertainty is its steering variance in units of its 0.1 scale.
    variance = math.exp(-6.0)
    np.testing.assert_allclose(result.logs["uncertainty"][:, 0], variance / 0.1**2, rtol=1e-3)


def test_after_the_handover_the_expert_supplies_every_control(car_rollout):
    task, rollout = car_rollout
    start = task.draw_start(np.random.default_rng(3))
    result = rollout.run(start, 2.0, threshold=0.0, arm_time=1.0)
    controls, mode, times = result.logs["control"], result.logs["mode"], result.logs["time"]
    handed = times[: len(mode)] >= 1.0
    assert np.all(mode[~handed] == LEARNER) and np.all(mode[handed] == EXPERT)
    assert result.handover_time == pytest.approx(1.0)
    assert not np.allclose(controls[handed, 0], STEERING)  # the expert steers now
    assert task.is_success(result.final_state)
