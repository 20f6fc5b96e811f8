"""The switch's hand-back: control returns to the learner only after the signal has stayed at
the stricter level for the whole dwell; take-overs and hand-backs are counted; a non-finite
signal blocks the hand-back; the latching switch is the paper's."""

import math

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from systems.switch import EXPERT, LEARNER, HandBackConfig, SwitchConfig
from tests.systems.test_switch import build

PERIOD = 0.02


def _run(uncertainty, hand_back, threshold=1.0, duration=1.0):
    config = SwitchConfig(period=PERIOD, threshold=threshold, hand_back=hand_back)
    diagram, switch, _, mode_log = build(lambda t: 1.0, uncertainty, config)
    simulator = Simulator(diagram)
    simulator.AdvanceTo(duration)
    context = switch.GetMyContextFromRoot(simulator.get_context())
    log = mode_log.FindLog(simulator.get_context())
    return switch, context, log.sample_times(), log.data()[0]


def _spike(t):
    """Above the threshold over [0.1, 0.2), calm (0.1, below half of it) after."""
    return 5.0 if 0.1 <= t < 0.2 else 0.1


def test_control_returns_after_the_dwell_and_not_one_tick_before():
    dwell = 0.2
    switch, context, times, mode = _run(_spike, HandBackConfig(margin=0.5, dwell=dwell))
    # The mode log samples every 0.01 s and shows a tick's decision from the next sample on.
    expert = times[mode == EXPERT]
    assert switch.handover_time(context) == pytest.approx(0.10)  # the spike's first tick
    assert expert.min() == pytest.approx(0.11, abs=1e-9)
    calm_from = 0.20  # the first tick that reads a calm signal
    back = calm_from + dwell - PERIOD  # ``dwell / period`` calm ticks, the last hands back
    assert expert.max() == pytest.approx(back, abs=1e-9)
    assert np.all(mode[times > back + 0.005] == LEARNER)
    assert switch.takeovers(context) == 1 and switch.handbacks(context) == 1


def test_a_signal_between_the_levels_breaks_the_dwell():
    # Calm, then between the hand-back level (0.5) and the threshold (1.0), then calm: the
    # dwell restarts when the signal leaves the stricter level.
    def signal(t):
        if 0.1 <= t < 0.2:
            return 5.0
        if 0.3 <= t < 0.34:
            return 0.8
        return 0.1

    _, context, times, mode = _run(signal, HandBackConfig(margin=0.5, dwell=0.2))
    expert = times[mode == EXPERT]
    assert expert.max() == pytest.approx(0.34 + 0.2 - PERIOD, abs=1e-9)


def test_a_nan_blocks_the_hand_back_and_the_latching_switch_never_hands_back():
    _, _, times, mode = _run(lambda t: 5.0 if t < 0.2 else math.nan, HandBackConfig(dwell=0.0))
    assert np.all(mode[times > 0.05] == EXPERT)
    switch, context, times, mode = _run(_spike, None)
    assert np.all(mode[times > 0.15] == EXPERT)
    assert switch.handbacks(context) == 0 and switch.takeovers(context) == 1


def test_repeated_spikes_count_each_take_over():
    def signal(t):
        return 5.0 if (0.1 <= t < 0.14) or (0.6 <= t < 0.64) else 0.1

    switch, context, _, _ = _run(signal, HandBackConfig(margin=0.5, dwell=0.1))
    assert switch.takeovers(context) == 2 and switch.handbacks(context) == 2


def test_threshold_zero_keeps_the_expert_throughout():
    switch, context, times, mode = _run(lambda t: 0.5, HandBackConfig(dwell=0.0), threshold=0.0)
    assert np.all(mode[times > 0.01] == EXPERT) and switch.handbacks(context) == 0


@pytest.mark.parametrize(
    "hand_back, match",
    [(HandBackConfig(margin=1.5), "margin"), (HandBackConfig(dwell=-1.0), "dwell")],
)
def test_bad_hand_back_settings_name_the_field(hand_back, match):
    with pytest.raises(ValueError, match=f"HandBackConfig.{match}"):
        SwitchConfig(hand_back=hand_back).validate()


def test_the_observation_stays_enabled_with_a_hand_back_and_stops_after_a_latch():
    for hand_back, after in ((HandBackConfig(margin=0.5, dwell=0.2), 1.0), (None, 0.0)):
        config = SwitchConfig(period=PERIOD, threshold=1.0, hand_back=hand_back)
        diagram, switch, _, _ = build(lambda t: 1.0, lambda t: 5.0 if t >= 0.1 else 0.1, config)
        simulator = Simulator(diagram)
        context = switch.GetMyContextFromRoot(simulator.get_context())
        port = switch.GetOutputPort("observation_enable")
        simulator.AdvanceTo(0.05)
        assert port.Eval(context)[0] == 1.0  # the learner drives
        simulator.AdvanceTo(0.5)
        assert port.Eval(context)[0] == after, hand_back  # the expert has taken over
