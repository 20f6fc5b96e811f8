"""The learner's compiled forecast and the recoverability monitor: the forecast is the mean
policy's closed loop through the given model, the risk reaches 1 where the cart could no longer
stop on the rail or the pole would not be up in time, and the tube follows the residuals."""

import math

import numpy as np
import pytest
import torch

from systems.forecast import StateLimit, mean_control, network_arrays
from systems.learning.dropout import dropout_sampling
from systems.learning.mean_network import MeanNetwork
from systems.learning.models.mlp import BayesianMLP, NormalizedPolicy
from systems.observation import angle_features
from systems.plants.cartpole import CartPoleModel
from systems.recoverability import ForecastConfig, RecoverabilityMonitor

PERIOD = 0.02
RAIL = [StateLimit(0, 2.4, velocity_index=1, deceleration=10.0 / 1.1)]
UPRIGHT = [StateLimit(0, 2.4), StateLimit(2, math.radians(15.0), angle=True)]


def _policy(seed=0) -> NormalizedPolicy:
    torch.manual_seed(seed)
    core = BayesianMLP(5, 1, hidden_sizes=(32, 32))
    return NormalizedPolicy(core, np.zeros(5), np.full(5, 2.0), np.array([0.5]), np.array([3.0]))


def constant_force(force: float) -> MeanNetwork:
    """A "network" whose mean is ``force`` everywhere."""
    return MeanNetwork(
        weights=np.zeros(10),
        biases=np.array([force, 0.0]),
        widths=np.array([5, 2]),
        input_mean=np.zeros(5),
        input_std=np.ones(5),
        output_mean=np.zeros(1),
        output_std=np.ones(1),
        activation=0,
    )


def _monitor(network, **config) -> RecoverabilityMonitor:
    config = ForecastConfig(path_limits=RAIL, terminal_limits=UPRIGHT, **config)
    return RecoverabilityMonitor(CartPoleModel(), network, PERIOD, config, 10.0)


def test_the_mean_network_is_the_policys_pass_without_masks_in_numpy_and_compiled():
    policy = _policy()
    network = MeanNetwork.from_model(policy)
    observations = np.random.default_rng(0).normal(size=(20, 5))
    with torch.no_grad(), dropout_sampling(policy, False):
        reference = policy(torch.as_tensor(observations, dtype=torch.float32))[0].numpy()[:, 0]
    numpy = np.array([network(o)[0] for o in observations])
    compiled = np.array([mean_control(o, *network_arrays(network))[0] for o in observations])
    np.testing.assert_allclose(numpy, reference, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(compiled, numpy, rtol=1e-12, atol=1e-12)


def test_the_forecast_is_the_learners_euler_closed_loop_through_the_given_parameters():
    network = MeanNetwork.from_model(_policy())
    monitor = _monitor(network)
    model = CartPoleModel()
    context = monitor.CreateDefaultContext()
    light = np.array([0.1, 0.1, 0.5, 9.8])
    monitor.get_model_parameters_input_port().FixValue(context, light)
    x = np.array([0.1, 0.0, 3.0, 0.2])
    states = monitor.forecast(context, x)
    expected = [x]
    for _ in range(states.shape[0] - 1):
        u = np.clip(network(angle_features(expected[-1], (2,))), -10, 10)
        expected.append(expected[-1] + PERIOD * model.dynamics(expected[-1], u, light))
    np.testing.assert_allclose(states, np.array(expected), rtol=1e-9, atol=1e-9)
    assert not np.allclose(states, monitor.forecast(monitor.CreateDefaultContext(), x))


def test_a_cart_pushed_at_full_force_is_unrecoverable_before_it_reaches_the_rail():
    pushed = _monitor(constant_force(10.0), horizon=0.6)
    context = pushed.CreateDefaultContext()
    at_rest = np.array([0.0, 0.0, math.pi, 0.0])
    risk = pushed.point_risk(context, at_rest)
    states = pushed.forecast(context, at_rest)
    assert risk > 1.0 and np.abs(states[:, 0]).max() < 2.4  # the stopping point leaves first
    idle = _monitor(constant_force(0.0))
    assert idle.point_risk(idle.CreateDefaultContext(), at_rest) < 0.01


def _tick(monitor, context, state, control=0.0, policy=(0.1, 0.1, 0.0)):
    monitor.get_input_port(0).FixValue(context, state)
    monitor.get_input_port(1).FixValue(context, [control])
    monitor.get_input_port(2).FixValue(context, list(policy))
    context.SetDiscreteState(monitor.EvalUniquePeriodicDiscreteUpdate(context))


def test_the_pole_must_be_forecast_up_at_the_end_once_the_end_is_in_reach():
    monitor = _monitor(constant_force(0.0), horizon=1.0, recovery_time=1.5, check_every=1)
    hanging, upright = np.array([0.0, 0.0, math.pi, 0.0]), np.zeros(4)
    for state, expected_high in ((hanging, True), (upright, False)):
        context = monitor.CreateDefaultContext()
        monitor.set_episode_end(context, 4.0)
        context.SetTime(2.0)  # the end is within the horizon and the recovery time: in reach
        _tick(monitor, context, state)
        assert (monitor.risk(context) > 1.0) == expected_high
        early = monitor.CreateDefaultContext()
        monitor.set_episode_end(early, 4.0)
        early.SetTime(0.5)  # ... but not from 0.5 s (the expert can still take over later)
        _tick(monitor, early, state)
        assert monitor.risk(early) < 0.01


def test_the_terminal_limits_hold_at_the_end_and_not_before_it():
    # The task judges success at the end: a learner that has the pole up only by then keeps
    # control; once the end is within the horizon plus the recovery time the forecast runs
    # to it, so a learner forecast to miss it still leaves the expert the recovery time.
    monitor = _monitor(constant_force(0.0), horizon=1.0, recovery_time=1.5)
    context = monitor.CreateDefaultContext()
    monitor.set_episode_end(context, 4.0)
    for now, expected in ((0.5, (50, 51, 50)), (1.6, (120, 120, 120)), (3.9, (5, 5, 5))):
        context.SetTime(now)
        assert monitor.forecast_span(context) == expected, now
    monitor.set_episode_end(context, math.inf)
    assert monitor.forecast_span(context) == (50, 51, 50)


def test_the_tube_follows_the_residuals_and_widens_the_risk():
    network = constant_force(0.0)
    with_tube, without = (
        _monitor(network, check_every=1),
        _monitor(network, check_every=1, tube=False),
    )
    model = CartPoleModel()
    light = np.array([0.1, 0.1, 0.5, 9.8])  # the plant the monitor's nominal model does not know
    x = np.array([0.5, 1.0, math.pi, 0.0])
    risks, radii = {}, {}
    for name, monitor in (("tube", with_tube), ("point", without)):
        context = monitor.CreateDefaultContext()
        state = x
        for _ in range(3):
            _tick(monitor, context, state, control=10.0)
            state = state + PERIOD * model.dynamics(state, np.array([10.0]), light)
        _tick(monitor, context, state, control=10.0)
        risks[name], radii[name] = monitor.risk(context), monitor.tube_radius(context)
    floor = ForecastConfig().residual_floor
    assert radii["tube"][1] > 0.1  # the velocity's residual: ~ h * (10 N / 0.2 kg - 10 / 1.1)
    assert np.all(radii["point"] == floor)
    assert risks["tube"] > 2 * risks["point"]


def test_the_tube_shrinks_back_once_the_residuals_do():
    monitor = _monitor(constant_force(0.0), check_every=1)
    context = monitor.CreateDefaultContext()
    model = CartPoleModel()
    state = np.array([0.0, 0.0, math.pi, 0.0])
    _tick(monitor, context, state)
    _tick(monitor, context, state + np.array([0.0, 0.5, 0.0, 0.0]))  # one jump of 0.5 m/s
    widest = monitor.tube_radius(context)[1]
    state = state + np.array([0.0, 0.5, 0.0, 0.0])
    for _ in range(60):  # the nominal model explains every later step
        state = state + PERIOD * model.dynamics(state, np.array([0.0]), model.default_parameters())
        _tick(monitor, context, state)
    assert widest > 0.4 and monitor.tube_radius(context)[1] < 0.01 * widest


def test_a_non_finite_policy_uncertainty_reads_nan_so_the_switch_hands_over():
    monitor = _monitor(constant_force(0.0))
    context = monitor.CreateDefaultContext()
    _tick(monitor, context, np.zeros(4), policy=(math.inf, 0.0, 0.0))
    assert np.all(np.isnan(monitor.GetOutputPort("uncertainty").Eval(context)))


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("horizon", 0.0, "horizon"),
        ("alpha", 1.5, "alpha"),
        ("check_every", 0, "check_every"),
        ("path_limits", [StateLimit(7, 1.0)], r"path_limits\[0\].index"),
    ],
)
def test_bad_forecast_settings_name_the_field(field, value, match):
    with pytest.raises(ValueError, match=match):
        _monitor(constant_force(0.0), **{field: value}) if field != "path_limits" else (
            RecoverabilityMonitor(
                CartPoleModel(),
                constant_force(0.0),
                PERIOD,
                ForecastConfig(path_limits=value),
                10.0,
            )
        )
