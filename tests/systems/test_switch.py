"""UncertaintySwitch under the Simulator: latching, arming, NaN hand-over, per-context threshold."""

import math

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

from systems.switch import EXPERT, LEARNER, SwitchConfig, UncertaintySwitch


class ScriptedPolicy(LeafSystem):
    """Outputs a learner control and an uncertainty given as functions of time."""

    def __init__(self, control, uncertainty):
        super().__init__()
        self.DeclareVectorOutputPort(
            "control", 1, lambda c, o: o.SetAtIndex(0, control(c.get_time()))
        )
        self.DeclareVectorOutputPort(
            "uncertainty", 3, lambda c, o: o.SetFromVector([uncertainty(c.get_time())] * 3)
        )


def build(control, uncertainty, config=None):
    builder = DiagramBuilder()
    policy = builder.AddSystem(ScriptedPolicy(control, uncertainty))
    expert = builder.AddSystem(ConstantVectorSource([-5.0]))
    switch = builder.AddSystem(UncertaintySwitch(config or SwitchConfig()))
    builder.Connect(policy.GetOutputPort("control"), switch.get_learner_control_input_port())
    builder.Connect(policy.GetOutputPort("uncertainty"), switch.get_uncertainty_input_port())
    builder.Connect(expert.get_output_port(), switch.get_expert_control_input_port())
    control_log = LogVectorOutput(switch.GetOutputPort("control"), builder, 0.01)
    mode_log = LogVectorOutput(switch.GetOutputPort("mode"), builder, 0.01)
    diagram = builder.Build()
    return diagram, switch, control_log, mode_log


def run(diagram, switch, threshold, arm_time, until):
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    switch_context = switch.GetMyMutableContextFromRoot(context)
    switch.set_threshold(switch_context, threshold)
    switch.set_arm_time(switch_context, arm_time)
    simulator.AdvanceTo(until)
    return simulator, switch_context


def test_hand_over_latches_even_after_the_uncertainty_falls_again():
    # Uncertainty spikes to 5 only inside [0.5, 0.6).
    diagram, switch, control_log, mode_log = build(
        lambda t: 2.0, lambda t: 5.0 if 0.5 <= t < 0.6 else 0.1
    )
    simulator, switch_context = run(diagram, switch, threshold=1.0, arm_time=0.0, until=1.0)
    modes = mode_log.FindLog(simulator.get_context()).data()[0]
    controls = control_log.FindLog(simulator.get_context()).data()[0]
    times = mode_log.FindLog(simulator.get_context()).sample_times()
    assert np.all(modes[times < 0.5] == LEARNER) and np.all(controls[times < 0.5] == 2.0)
    assert np.all(modes[times > 0.55] == EXPERT) and np.all(controls[times > 0.55] == -5.0)
    assert switch.handover_time(switch_context) == pytest.approx(0.5)


def test_no_hand_over_before_the_arming_time():
    diagram, switch, _, mode_log = build(lambda t: 2.0, lambda t: 5.0)  # always above
    simulator, switch_context = run(diagram, switch, threshold=1.0, arm_time=0.3, until=1.0)
    log = mode_log.FindLog(simulator.get_context())
    modes, times = log.data()[0], log.sample_times()
    assert np.all(modes[times < 0.3] == LEARNER)
    assert np.all(modes[times > 0.31] == EXPERT)
    assert switch.handover_time(switch_context) == pytest.approx(0.3)


@pytest.mark.parametrize(
    "control, uncertainty",
    [(lambda t: math.nan, lambda t: 0.1), (lambda t: 2.0, lambda t: math.inf)],
)
def test_non_finite_learner_output_hands_over_even_unarmed(control, uncertainty):
    diagram, switch, control_log, mode_log = build(control, uncertainty)
    simulator, switch_context = run(diagram, switch, threshold=1e9, arm_time=100.0, until=0.2)
    controls = control_log.FindLog(simulator.get_context()).data()[0]
    assert np.all(np.isfinite(controls))  # nothing non-finite ever leaves the switch
    assert switch.handover_time(switch_context) == 0.0
    assert mode_log.FindLog(simulator.get_context()).data()[0][-1] == EXPERT


def test_threshold_is_a_context_parameter_changed_without_rebuilding():
    diagram, switch, _, _ = build(lambda t: 2.0, lambda t: 0.501 + t)  # rises linearly
    handovers = []
    for threshold in (0.8, 1.2, 10.0):
        _, switch_context = run(diagram, switch, threshold, arm_time=0.0, until=1.0)
        handovers.append(switch.handover_time(switch_context))
    assert handovers[0] == pytest.approx(0.30)  # first tick with 0.501 + t > 0.8
    assert handovers[1] == pytest.approx(0.70)
    assert math.isnan(handovers[2])


def test_selected_uncertainty_is_the_compared_one():
    class Split(ScriptedPolicy):
        def __init__(self):
            LeafSystem.__init__(self)
            self.DeclareVectorOutputPort("control", 1, lambda c, o: o.SetAtIndex(0, 1.0))
            self.DeclareVectorOutputPort(
                "uncertainty", 3, lambda c, o: o.SetFromVector([3.0, 0.1, 2.9])
            )

    for which, expected in (("total", True), ("epistemic", False), ("aleatoric", True)):
        builder = DiagramBuilder()
        policy = builder.AddSystem(Split())
        expert = builder.AddSystem(ConstantVectorSource([0.0]))
        switch = builder.AddSystem(UncertaintySwitch(SwitchConfig(uncertainty=which)))
        builder.Connect(policy.GetOutputPort("control"), switch.get_learner_control_input_port())
        builder.Connect(policy.GetOutputPort("uncertainty"), switch.get_uncertainty_input_port())
        builder.Connect(expert.get_output_port(), switch.get_expert_control_input_port())
        diagram = builder.Build()
        _, switch_context = run(diagram, switch, threshold=1.0, arm_time=0.0, until=0.1)
        assert (not math.isnan(switch.handover_time(switch_context))) == expected, which


def test_output_control_is_clipped_to_the_force_limit():
    # The learner asks for +50 N before 0.05 s and -50 N from then on.
    diagram, switch, control_log, _ = build(lambda t: 50.0 if t < 0.05 else -50.0, lambda t: 0.0)
    simulator, _ = run(diagram, switch, threshold=1.0, arm_time=0.0, until=0.1)
    log = control_log.FindLog(simulator.get_context())
    controls, times = log.data()[0], log.sample_times()
    assert times.size == 11  # samples at 0, 0.01, ..., 0.1
    np.testing.assert_array_equal(controls[times < 0.05 - 1e-9], 10.0)  # the upper limit
    np.testing.assert_array_equal(controls[times > 0.05 + 1e-9], -10.0)  # the lower limit


@pytest.mark.parametrize(
    "kwargs, field",
    [({"uncertainty": "variance"}, "uncertainty"), ({"period": 0.0}, "period")],
)
def test_bad_config_raises_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        UncertaintySwitch(SwitchConfig(**kwargs))
