"""The learned switching signal of ThriftyDAgger and SafeDAgger: the classifier's levels, the
novelty beside the risk, its features, and a non-finite input handing over."""

import math

import numpy as np
import pytest

from diagrams.algorithms.learned_risk import (
    failure_labels,
    fit_classifier,
    load_signal,
    save_signal,
)
from systems.learned_risk import LearnedRiskSignal, risk_features


def _classifier():
    """Risk high where the cart is far right (``x > 1``), low elsewhere."""
    rng = np.random.default_rng(0)
    states = np.column_stack([rng.uniform(-2, 2, 3000), rng.normal(size=(3000, 3))])
    features = risk_features(states, rng.uniform(0, 4, 3000), 4.0, (2,))
    return fit_classifier(features, (states[:, 0] > 1.0).astype(float), seed=0, epochs=30)


def _signal(network, **levels):
    return LearnedRiskSignal(network, 4, 1, (2,), **levels)


def _evaluate(box, state, novelty=0.1, time=1.0):
    context = box.CreateDefaultContext()
    context.SetTime(time)
    box.set_episode_end(context, 4.0)
    box.get_input_port(0).FixValue(context, state)
    box.get_input_port(1).FixValue(context, [0.0])
    box.get_input_port(2).FixValue(context, [novelty, novelty, 0.0])
    return box.GetOutputPort("uncertainty").Eval(context)[0], box.GetOutputPort("signals").Eval(
        context
    )


def test_the_classifier_learns_where_the_risk_is_and_the_level_scales_it(tmp_path):
    network = _classifier()
    save_signal(tmp_path / "risk.npz", network, risk_scale=0.5, novelty_scale=2.0)
    loaded, levels = load_signal(tmp_path / "risk.npz")
    assert levels == {"risk_scale": 0.5, "novelty_scale": 2.0}
    box = _signal(loaded, **levels)
    risky, _ = _evaluate(box, np.array([1.8, 0.0, 0.1, 0.0]))
    safe, signals = _evaluate(box, np.array([-1.5, 0.0, 0.1, 0.0]))
    assert risky > 1.0 > safe  # the switch's threshold 1 is the level
    assert signals[0] == pytest.approx(0.1 / 2.0)  # the novelty, scaled
    novel, _ = _evaluate(box, np.array([-1.5, 0.0, 0.1, 0.0]), novelty=5.0)
    assert novel == pytest.approx(2.5)  # the larger of novelty and risk


def test_a_non_finite_novelty_or_state_hands_over():
    box = _signal(_classifier(), risk_scale=0.5)
    value, _ = _evaluate(box, np.zeros(4), novelty=math.nan)
    assert math.isnan(value)
    value, _ = _evaluate(box, np.array([math.inf, 0.0, 0.0, 0.0]))
    assert value == math.inf


def test_failure_targets_discount_the_ticks_to_the_failure():
    times = np.arange(5) * 0.02
    np.testing.assert_allclose(
        failure_labels(times, True, 0.5, 0.02), [1 / 16, 1 / 8, 1 / 4, 1 / 2, 1]
    )
    assert not failure_labels(times, False, 0.5, 0.02).any()


def test_the_features_are_the_observation_and_the_share_of_the_episode_left():
    features = risk_features(np.array([[0.5, 1.0, math.pi, 2.0]]), np.array([1.0]), 4.0, (2,))
    np.testing.assert_allclose(features[0], [0.5, 1.0, 0.0, -1.0, 2.0, 0.75], atol=1e-12)
    assert risk_features(np.zeros((1, 4)), np.array([9.0]), math.inf, (2,))[0, -1] == 1.0


def test_a_classifier_of_the_wrong_size_names_its_inputs():
    with pytest.raises(ValueError, match="takes 6 inputs"):
        LearnedRiskSignal(_classifier(), 5, 1, (2,), risk_scale=0.5)
