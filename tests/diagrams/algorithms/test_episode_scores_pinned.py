"""``episode_scores`` reads the trace from the arming time on, the tick at that time included."""

import math

from diagrams.algorithms.rules.conformal import episode_scores


def test_a_tick_exactly_at_the_arming_time_counts():
    """The switch is armed from ``t'`` on, so a tick at exactly ``t'`` is compared (``>=``):
    the episode whose largest signal sits at ``t'`` scores it, and an episode whose only armed
    tick is at ``t'`` scores that tick rather than ``-inf`` (never armed)."""
    traces = [
        [[0.0, 9.0], [0.25, 5.0], [0.5, 1.0], [0.75, 2.0]],  # max of the armed part at t'
        [[0.0, 9.0], [0.25, 3.0]],  # the only tick from t' on is at t'
        [[0.0, 9.0], [0.125, 3.0]],  # no tick from t' on
    ]
    scores = episode_scores(traces, [0.25, 0.25, 0.25])
    assert scores.tolist() == [5.0, 3.0, -math.inf]
