"""Controls of any size in the policy and the switch: a vector control's variances reduced to
the switch's scalar in the declared units, and a learner that supplies some of the controls."""

import math

import numpy as np
import pytest
import torch

from systems.learning import BayesianMLP, mc_predict
from systems.policy import BayesianPolicy, PolicyConfig, uncertainty_columns
from systems.switch import EXPERT, LEARNER, SwitchConfig, UncertaintySwitch


def _two_control_network() -> BayesianMLP:
    """Means ``[0.5, -2.0]`` and log variances ``[-2, 1]`` whatever the input or the masks."""
    network = BayesianMLP(3, 2, hidden_sizes=(4,))
    with torch.no_grad():
        network.output.layer.weight.zero_()
        network.output.layer.bias.copy_(torch.tensor([0.5, -2.0, -2.0, 1.0]))
    return network.eval()


def test_a_vector_controls_variances_sum_in_the_declared_units():
    config = PolicyConfig(num_samples=8, force_limit=1.5, control_scale=[0.5, 2.0])
    policy = BayesianPolicy(_two_control_network(), 3, config, num_controls=2)
    control, uncertainty = policy.predict(np.zeros(3))
    np.testing.assert_allclose(control, [0.5, -1.5])  # the second clipped at the force limit
    expected = math.exp(-2.0) / 0.5**2 + math.exp(1.0) / 2.0**2  # aleatoric: no epistemic
    np.testing.assert_allclose(uncertainty, [expected, 0.0, expected], rtol=1e-5, atol=1e-9)
    prediction = mc_predict(_two_control_network(), torch.zeros(1, 3), 4)
    unscaled = uncertainty_columns(prediction)[0]
    np.testing.assert_allclose(unscaled[0], math.exp(-2.0) + math.exp(1.0), rtol=1e-5)


def test_the_policy_refuses_units_for_another_number_of_controls():
    with pytest.raises(ValueError, match="control_scale has 1 entries for 2 controls"):
        BayesianPolicy(_two_control_network(), 3, PolicyConfig(control_scale=[1.0]), None, 2)
    with pytest.raises(ValueError, match=r"control_scale\[0\] must be finite and > 0"):
        PolicyConfig(control_scale=[0.0]).validate()
    policy = BayesianPolicy(_two_control_network(), 3, PolicyConfig(), num_controls=3)
    with pytest.raises(ValueError, match="predicts 2 controls, the policy declares 3"):
        policy.predict(np.zeros(3))


def _switch_outputs(switch: UncertaintySwitch, learner, expert, uncertainty, latched=False):
    context = switch.CreateDefaultContext()
    switch.GetInputPort("learner_control").FixValue(context, learner)
    switch.GetInputPort("expert_control").FixValue(context, expert)
    switch.GetInputPort("uncertainty").FixValue(context, uncertainty)
    if latched:
        context.SetDiscreteState(0, [EXPERT, 0.0, 0.0, 1.0, 0.0])
    return {
        name: switch.GetOutputPort(name).Eval(context).copy()
        for name in ("control", "mode", "handover_request")
    }


def test_the_learner_supplies_its_controls_and_the_expert_the_rest():
    switch = UncertaintySwitch(SwitchConfig(force_limit=1.0), 3, learned_controls=[2, 0])
    assert switch.GetInputPort("learner_control").size() == 2
    assert switch.GetInputPort("expert_control").size() == switch.GetOutputPort("control").size()
    calm = [0.1, 0.0, 0.0]
    out = _switch_outputs(switch, [0.3, -0.4], [0.7, 0.8, 0.9], calm)
    np.testing.assert_array_equal(out["control"], [-0.4, 0.8, 0.3])  # learned entries in order
    assert out["mode"][0] == LEARNER
    assert out["handover_request"][0] == EXPERT  # the expert solves: it supplies control 1
    latched = _switch_outputs(switch, [0.3, -0.4], [0.7, 0.8, 5.0], calm, latched=True)
    np.testing.assert_array_equal(latched["control"], [0.7, 0.8, 1.0])  # the expert's, clipped


def test_a_learner_of_every_control_lets_the_expert_rest_and_nan_never_passes():
    switch = UncertaintySwitch(SwitchConfig(), 2)
    out = _switch_outputs(switch, [1.0, 2.0], [3.0, 4.0], [0.1, 0.0, 0.0])
    assert out["handover_request"][0] == LEARNER
    np.testing.assert_array_equal(out["control"], [1.0, 2.0])
    out = _switch_outputs(switch, [math.nan, 2.0], [3.0, math.inf], [0.1, 0.0, 0.0])
    assert out["handover_request"][0] == EXPERT
    np.testing.assert_array_equal(out["control"], [3.0, 2.0])  # never a non-finite control


@pytest.mark.parametrize(
    "learned, match",
    [([], "distinct"), ([0, 0], "distinct"), ([2], r"must lie in 0..1"), ([-1], r"0..1")],
)
def test_learned_controls_outside_the_plant_are_named(learned, match):
    with pytest.raises(ValueError, match=match):
        UncertaintySwitch(SwitchConfig(), 2, learned_controls=learned)
