"""UncertaintySwitch's decision rule at its boundaries, driven tick by tick through its ports.

Each tick fixes the three inputs on the switch's own context, sets the time and applies the
switch's periodic discrete update (``EvalUniquePeriodicDiscreteUpdate``), as the Simulator does at
``t_k``. The hand-over rule is ``uncertainty[selected] > threshold`` once ``t >= arm_time``; the
``control`` output is the active control clipped to ``[-force_limit, force_limit]``.
"""

import math

import numpy as np
import pytest

from systems.switch import EXPERT, LEARNER, UNCERTAINTY_NAMES, SwitchConfig, UncertaintySwitch


def fix_inputs(switch, context, learner, expert, uncertainty):
    switch.get_learner_control_input_port().FixValue(context, [learner])
    switch.get_expert_control_input_port().FixValue(context, [expert])
    switch.get_uncertainty_input_port().FixValue(context, np.asarray(uncertainty, dtype=float))


def tick(switch, context, time, learner=1.0, expert=-1.0, uncertainty=(0.0, 0.0, 0.0)):
    """One decision at ``time``; returns the latched mode after it."""
    context.SetTime(time)
    fix_inputs(switch, context, learner, expert, uncertainty)
    context.SetDiscreteState(switch.EvalUniquePeriodicDiscreteUpdate(context))
    return switch.GetOutputPort("mode").Eval(context)[0]


def make(threshold, arm_time=0.0, **config):
    switch = UncertaintySwitch(SwitchConfig(**config))
    context = switch.CreateDefaultContext()
    switch.set_threshold(context, threshold)
    switch.set_arm_time(context, arm_time)
    return switch, context


# -- the threshold comparison is strict ------------------------------------------------------


@pytest.mark.parametrize("threshold", [0.3, 1.0, 7.25])
def test_uncertainty_equal_to_the_threshold_does_not_hand_over(threshold):
    switch, context = make(threshold)
    request = switch.GetOutputPort("handover_request")
    for k, value in enumerate([threshold, np.nextafter(threshold, -math.inf), threshold]):
        context.SetTime(0.02 * k)
        fix_inputs(switch, context, 1.0, -1.0, [value] * 3)
        assert request.Eval(context)[0] == LEARNER, value  # the preview agrees
        assert tick(switch, context, 0.02 * k, uncertainty=[value] * 3) == LEARNER, value
    assert math.isnan(switch.handover_time(context))
    assert switch.GetOutputPort("control").Eval(context)[0] == 1.0  # the learner still drives


@pytest.mark.parametrize("threshold", [0.3, 1.0, 7.25])
def test_uncertainty_just_above_the_threshold_hands_over_at_that_tick(threshold):
    switch, context = make(threshold)
    assert tick(switch, context, 0.00, uncertainty=[threshold] * 3) == LEARNER
    above = np.nextafter(threshold, math.inf)
    context.SetTime(0.02)
    fix_inputs(switch, context, 1.0, -1.0, [above] * 3)
    assert switch.GetOutputPort("handover_request").Eval(context)[0] == EXPERT
    assert tick(switch, context, 0.02, uncertainty=[above] * 3) == EXPERT
    assert switch.handover_time(context) == 0.02
    assert switch.GetOutputPort("control").Eval(context)[0] == -1.0  # the expert drives
    # Latched: back at (or below) the threshold it stays with the expert.
    assert tick(switch, context, 0.04, uncertainty=[threshold] * 3) == EXPERT
    assert switch.handover_time(context) == 0.02


def test_arming_starts_exactly_at_arm_time():
    switch, context = make(threshold=1.0, arm_time=0.1)
    high = [5.0, 5.0, 5.0]
    assert tick(switch, context, 0.0, uncertainty=high) == LEARNER
    assert tick(switch, context, np.nextafter(0.1, 0.0), uncertainty=high) == LEARNER
    assert math.isnan(switch.handover_time(context))
    assert tick(switch, context, 0.1, uncertainty=high) == EXPERT
    assert switch.handover_time(context) == 0.1


# -- only the configured uncertainty entry is compared ---------------------------------------


@pytest.mark.parametrize("which", UNCERTAINTY_NAMES)
def test_only_the_selected_uncertainty_entry_decides(which):
    threshold, arm_time = 1.0, 0.04
    index = UNCERTAINTY_NAMES.index(which)
    selected_high = np.full(3, 0.5)  # the others below the threshold
    selected_high[index] = 1.5
    selected_low = np.full(3, 1.5)  # the others above the threshold
    selected_low[index] = 0.5

    switch, context = make(threshold, arm_time, uncertainty=which)
    assert switch.uncertainty_index == index
    # The others above and the selected one below: never a hand-over, armed or not.
    for k in range(5):
        assert tick(switch, context, 0.02 * k, uncertainty=selected_low) == LEARNER, (which, k)
    assert math.isnan(switch.handover_time(context))

    switch, context = make(threshold, arm_time, uncertainty=which)
    # The selected one above and the others below: hands over at the first armed tick.
    assert tick(switch, context, 0.00, uncertainty=selected_high) == LEARNER
    assert tick(switch, context, 0.02, uncertainty=selected_high) == LEARNER
    assert tick(switch, context, 0.04, uncertainty=selected_high) == EXPERT
    assert switch.handover_time(context) == 0.04


# -- the control output is clipped at both limits --------------------------------------------


@pytest.mark.parametrize(
    "value, expected",
    [
        (25.0, 4.0),
        (4.0 + 1e-9, 4.0),
        (4.0, 4.0),
        (3.5, 3.5),
        (0.0, 0.0),
        (-3.5, -3.5),
        (-4.0, -4.0),
        (-4.0 - 1e-9, -4.0),
        (-25.0, -4.0),
    ],
)
def test_control_is_clipped_to_the_force_limit_on_both_sides(value, expected):
    # force_limit differs from the default 10 N, so the configured limit is the one applied.
    switch, context = make(threshold=1.0, force_limit=4.0)
    control = switch.GetOutputPort("control")
    # Learner mode: the learner's control, clipped.
    assert tick(switch, context, 0.0, learner=value, expert=0.0) == LEARNER
    assert control.Eval(context)[0] == expected
    # Expert mode: the expert's control, clipped the same way.
    assert tick(switch, context, 0.02, learner=0.0, expert=value, uncertainty=[2.0] * 3) == EXPERT
    assert control.Eval(context)[0] == expected
