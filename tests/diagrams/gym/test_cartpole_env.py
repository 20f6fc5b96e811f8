"""The Gymnasium face of the cart-pole: Gym's checker passes, episodes through the env equal
Simulator runs of the same diagram, and the expert fallback takes over as the switch does."""

import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator

from diagrams.expert_rollout import ExpertRollout
from diagrams.gym.cartpole_env import (
    CartPoleEnvConfig,
    CartPoleSwingUpEnv,
    ExpertFallback,
    make_env_diagram,
)
from diagrams.tasks.cartpole import CartPoleTask
from systems.control.mpc import DdpMpcController
from systems.switch import SwitchConfig


@pytest.mark.parametrize("observation", ["state", "camera"])
def test_gymnasium_s_checker_passes(observation):
    env = CartPoleSwingUpEnv(CartPoleEnvConfig(observation=observation))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # Gym's advice on unbounded boxes
        check_env(env, skip_render_check=True)


def _simulator_states(start, actions):
    """The env's diagram under a plain Simulator, one action held per period."""
    config, task = CartPoleEnvConfig(), CartPoleTask()
    diagram, plant, _ = make_env_diagram(config, task)
    simulator = Simulator(diagram)
    ApplySimulatorConfig(task.simulator_config(), simulator)
    root = simulator.get_mutable_context()
    plant.GetMyMutableContextFromRoot(root).SetContinuousState(start)
    simulator.Initialize()
    states = []
    for k, action in enumerate(actions):
        diagram.GetInputPort("action").FixValue(root, action)
        simulator.AdvanceTo((k + 1) * config.period)
        states.append(diagram.GetOutputPort("state").Eval(root).copy())
    return np.array(states)


def _env_states(env, seed, actions):
    env.reset(seed=seed)
    start = env.state()
    states = []
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        states.append(env.state())
        assert not (terminated or truncated)
    return start, np.array(states)


def test_a_random_policy_episode_equals_the_simulator_run():
    env = CartPoleSwingUpEnv()
    env.action_space.seed(7)
    actions = [env.action_space.sample() for _ in range(50)]
    start, states = _env_states(env, 3, actions)
    np.testing.assert_array_equal(states, _simulator_states(start, actions))


def test_an_expert_episode_equals_the_expert_s_closed_loop_run():
    env = CartPoleSwingUpEnv()
    env.reset(seed=5)
    start = env.state()
    task = CartPoleTask()
    rollout = ExpertRollout(task, DdpMpcController(task.expert_model()), 0.02)
    episode = rollout.run(start, 2.0)
    # the aligned logs: control[k] acted on [t_k, t_(k+1)), which ended in state[k + 1]
    actions = episode.logs["control"][:100].reshape(-1, 1)
    _, states = _env_states(env, 5, actions)
    # Equal to rounding: Drake computes its periodic event times in its own arithmetic, so the
    # closed loop's Euler steps differ from k * period in the last bit now and then.
    np.testing.assert_allclose(states, episode.logs["state"][1:101], rtol=0, atol=1e-12)


def test_reset_is_seeded_and_a_non_finite_action_never_reaches_the_plant():
    env = CartPoleSwingUpEnv()
    first, _ = env.reset(seed=11)
    again, _ = env.reset(seed=11)
    np.testing.assert_array_equal(first, again)
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([np.nan]))
    with pytest.raises(ValueError, match="observation"):
        CartPoleSwingUpEnv(CartPoleEnvConfig(observation="lidar"))


def test_the_fallback_hands_over_once_armed_and_the_expert_swings_up():
    switch = SwitchConfig(threshold=0.5, arm_time=1.0)
    env = ExpertFallback(CartPoleSwingUpEnv(), lambda observation: 1.0, switch)
    env.reset(seed=1)
    modes, total = [], 0.0
    for _ in range(400):
        _, reward, terminated, truncated, info = env.step(np.array([3.0]))
        modes.append(info["mode"])
        total += reward
        if terminated or truncated:
            break
    assert truncated and not terminated
    assert modes.index(1.0) == 50  # armed at 1 s = 50 steps, latched from then on
    assert all(modes[50:])
    assert total > 100  # upright for more than 2 s of the 8


def test_the_fallback_takes_over_at_once_on_a_non_finite_uncertainty():
    env = ExpertFallback(CartPoleSwingUpEnv(), lambda observation: np.nan, SwitchConfig())
    env.reset(seed=2)
    _, _, _, _, info = env.step(np.array([0.0]))
    assert info["mode"] == 1.0


def test_gym_s_reward_and_termination():
    env = CartPoleSwingUpEnv()
    env.reset(options={"state": [0.0, 0.0, np.pi, 0.0]})
    assert env.step(np.array([0.0]))[1] == 0.0  # hanging: no reward
    env.reset(options={"state": [0.0, 0.0, 2 * np.pi + 0.01, 0.0]})
    assert env.step(np.array([0.0]))[1] == 1.0  # upright (wrapped): Gym's +1
    env.reset(options={"state": [2.3, 1.0, np.pi, 0.0]})
    for _ in range(50):
        _, reward, terminated, truncated, _ = env.step(np.array([10.0]))
        if terminated:
            break
    assert terminated and not truncated and reward == 0.0
    assert abs(env.state()[0]) >= 2.4
