"""What a perception-DAgger refit trains on: every frame so far, or the round's visits with a
replay drawn from the earlier frames."""

import numpy as np
import pytest

from diagrams.experiments.vision.config import PerceptionLearnerConfig
from diagrams.experiments.vision.perception import refit_data


def _parts(lengths):
    """Frames whose single pixel is their index across all parts, states the same index."""
    frames, states, start = [], [], 0
    for length in lengths:
        index = np.arange(start, start + length, dtype=np.float32)
        frames.append(index.reshape(-1, 1, 1, 1))
        states.append(np.column_stack([index, -index]))
        start += length
    return frames, states


def test_without_replay_a_refit_trains_on_every_frame_so_far():
    frames, states = _parts([30, 8, 5])
    all_frames, all_states = refit_data(frames, states, None, seed=1)
    np.testing.assert_array_equal(all_frames.ravel(), np.arange(43))
    np.testing.assert_array_equal(all_states[:, 0], np.arange(43))


def test_replay_keeps_every_visit_and_draws_r_times_as_many_earlier_frames():
    frames, states = _parts([30, 8, 5])
    picked, picked_states = refit_data(frames, states, 2.0, seed=1)
    index = picked.ravel()
    assert len(index) == 5 + 10
    np.testing.assert_array_equal(index[-5:], np.arange(38, 43))  # the round's visits, all
    earlier = index[:10]
    assert len(set(earlier)) == 10 and earlier.max() < 38  # drawn without replacement
    assert np.all(np.diff(earlier) > 0)  # in their order
    np.testing.assert_array_equal(picked_states[:, 0], index)  # frames keep their states
    again, _ = refit_data(frames, states, 2.0, seed=1)
    np.testing.assert_array_equal(again, picked)  # seeded
    other, _ = refit_data(frames, states, 2.0, seed=2)
    assert not np.array_equal(other, picked)


def test_replay_larger_than_the_earlier_frames_takes_them_all():
    frames, states = _parts([4, 6])
    picked, _ = refit_data(frames, states, 3.0, seed=0)
    np.testing.assert_array_equal(picked.ravel(), np.arange(10))


def test_the_replay_ratio_must_be_positive():
    with pytest.raises(ValueError, match="dagger_replay"):
        PerceptionLearnerConfig(dagger_replay=0.0).validate()
