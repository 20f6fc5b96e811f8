"""The model-surprise signal: silent on the nominal plant, loud at once after a plant change,
and wired between the policy and the switch with the ``uncertainty`` conventions."""

import math

import numpy as np
import pytest
import torch

from diagrams.disturbances import PlantParameterChange
from diagrams.hybrid import MakeHybridRollout
from diagrams.tasks.cartpole import CartPoleTask
from systems.learning import BayesianMLP
from systems.model_surprise import ModelSurpriseConfig, ModelSurpriseSignal
from systems.plants.cartpole import CartPoleModel
from systems.policy import PolicyConfig

START = np.array([0.05, 0.0, 0.1, 0.0])


def _signal_context(signal, state, control, uncertainty):
    context = signal.CreateDefaultContext()
    signal.get_state_input_port().FixValue(context, state)
    signal.get_control_input_port().FixValue(context, control)
    signal.get_uncertainty_input_port().FixValue(context, uncertainty)
    return context


def _tick(signal, context):
    """One periodic update, as the Simulator would run it at a tick."""
    state = context.get_mutable_discrete_state()
    signal.CalcForcedDiscreteVariableUpdate(context, state)
    context.SetDiscreteState(state)


def test_the_surprise_is_the_unexplained_rate_of_change_and_combines_by_maximum():
    model = CartPoleModel()
    signal = ModelSurpriseSignal(
        model, 0.02, ModelSurpriseConfig(policy_scale=2.0, surprise_scale=4.0)
    )
    context = _signal_context(signal, START, [3.0], [1.0, 0.5, 0.5])
    _tick(signal, context)
    assert signal.surprise(context) == 0.0  # nothing to compare yet
    predicted = signal.predict(START, np.array([3.0]))
    moved = predicted + np.array([0.0, 0.1, 0.0, -0.3])  # 5 m/s^2 and -15 rad/s^2 unexplained
    signal.get_state_input_port().FixValue(context, moved)
    _tick(signal, context)
    assert signal.surprise(context) == pytest.approx(0.3 / 0.02)
    output = signal.GetOutputPort("uncertainty").Eval(context)
    np.testing.assert_allclose(output, [15.0 / 4.0, 15.0 / 4.0, 0.25])
    np.testing.assert_allclose(signal.GetOutputPort("signals").Eval(context), [0.5, 3.75])


def test_a_non_finite_policy_uncertainty_or_state_reaches_the_switch_as_non_finite():
    signal = ModelSurpriseSignal(CartPoleModel(), 0.02)
    context = _signal_context(signal, START, [0.0], [np.nan, 0.1, 0.1])
    assert math.isinf(signal.GetOutputPort("uncertainty").Eval(context)[0])  # NaN: no variance
    _tick(signal, context)
    signal.get_state_input_port().FixValue(context, [np.nan, 0.0, 0.0, 0.0])
    signal.get_uncertainty_input_port().FixValue(context, [0.1, 0.1, 0.1])
    _tick(signal, context)
    assert math.isinf(signal.surprise(context))


def test_compare_policy_passes_the_policy_on_and_still_measures_the_surprise():
    config = ModelSurpriseConfig(policy_scale=2.0, surprise_scale=4.0, compare="policy")
    signal = ModelSurpriseSignal(CartPoleModel(), 0.02, config)
    context = _signal_context(signal, START, [3.0], [1.0, 0.5, 0.5])
    _tick(signal, context)
    moved = signal.predict(START, np.array([3.0])) + np.array([0.0, 0.0, 0.0, -0.3])
    signal.get_state_input_port().FixValue(context, moved)
    _tick(signal, context)
    np.testing.assert_allclose(signal.GetOutputPort("uncertainty").Eval(context), [0.5, 0.25, 0.25])
    np.testing.assert_allclose(signal.GetOutputPort("signals").Eval(context), [0.5, 3.75])


def test_bad_config_names_the_field():
    with pytest.raises(ValueError, match="surprise_scale"):
        ModelSurpriseConfig(surprise_scale=0.0).validate()
    with pytest.raises(ValueError, match="compare"):
        ModelSurpriseConfig(compare="both").validate()


@pytest.fixture(scope="module")
def rollout():
    """The hybrid loop with the surprise signal between the policy and the switch; the
    policy's own uncertainty is scaled away, so only the surprise can hand over."""
    torch.manual_seed(0)
    network = BayesianMLP(5, 1, hidden_sizes=(16, 16)).eval()
    signal = ModelSurpriseSignal(
        CartPoleModel(), 0.02, ModelSurpriseConfig(policy_scale=1e12, surprise_scale=1.0)
    )
    return MakeHybridRollout(CartPoleTask(), network, PolicyConfig(num_samples=4), signal=signal)


def test_the_nominal_plant_is_no_surprise_and_a_plant_change_hands_over_at_once(rollout):
    change = PlantParameterChange(0.3, {"cart_mass": 0.1}, expert_knows=True)
    result = rollout.run(START, 0.6, threshold=1.0, disturbance=change, policy_seed=0)
    times = result.logs["time"][: result.logs["uncertainty"].shape[0]]
    compared = result.logs["uncertainty"][:, 0]
    assert np.all(compared[times < 0.3] < 1e-6)  # the plant integrates the model's own step
    # The first tick after t' sees the changed plant; the switch latches at the next one.
    assert 0.3 < result.handover_time <= 0.3 + 2 * 0.02 + 1e-9
    nominal = rollout.run(START, 0.6, threshold=1.0, policy_seed=0)
    assert math.isnan(nominal.handover_time)
