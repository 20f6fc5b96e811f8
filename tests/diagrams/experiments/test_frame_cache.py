"""The camera job's frame cache: a rendered frame is reused only for the state it shows."""

import math

import numpy as np

from diagrams.experiments.vision.frames import cached_frames, frames_key, render_frames
from systems.perception.camera import CameraObservationConfig
from systems.plants.cartpole import CartPoleParams

STATES = np.array(
    [[0.0, 0.0, math.pi, 0.0], [0.5, 0.0, 0.3, 0.0], [-1.0, 0.0, 1.0, 0.0], [0.2, 0.0, 0.0, 0.0]]
)
CAMERA = CameraObservationConfig(frames=2, frame_interval=1)


def test_a_cached_frame_is_never_reused_for_another_state(tmp_path):
    path = tmp_path / "frames.npz"
    first = cached_frames(path, STATES, CAMERA, progress=False)
    np.testing.assert_array_equal(
        first.frames, render_frames(STATES, CAMERA, progress=False).frames
    )
    moved = STATES.copy()
    moved[2, 2] += 0.4  # the pole of one state turned: its frame must be rendered again
    again = cached_frames(path, moved, CAMERA, progress=False)
    fresh = render_frames(moved, CAMERA, progress=False)
    np.testing.assert_array_equal(again.frames, fresh.frames)
    assert np.abs(again.frames[2] - first.frames[2]).max() > 0.05
    # The file now holds the moved states' frames: the original states render theirs again.
    back = cached_frames(path, STATES, CAMERA, progress=False)
    np.testing.assert_array_equal(back.frames, first.frames)


def test_the_same_states_are_read_back_bit_for_bit_without_rendering(tmp_path, monkeypatch):
    path = tmp_path / "frames.npz"
    first = cached_frames(path, STATES, CAMERA, progress=False)

    def no_rendering(*args, **kwargs):
        raise AssertionError("the cached frames were rendered again")

    monkeypatch.setattr("diagrams.experiments.vision.frames.render_frames", no_rendering)
    second = cached_frames(path, STATES.copy(), CAMERA, progress=False)
    np.testing.assert_array_equal(second.frames, first.frames)
    np.testing.assert_array_equal(second.novel_object_pixels, first.novel_object_pixels)
    assert second.frames.dtype == np.float32


def test_the_key_covers_the_camera_the_plant_the_labels_and_every_bit_of_the_states():
    key = frames_key(STATES, CAMERA, None, True)
    assert key == frames_key(STATES.copy(), CAMERA, CartPoleParams(), True)
    nudged = STATES.copy()
    nudged[0, 0] = np.nextafter(nudged[0, 0], 1.0)
    others = [
        frames_key(nudged, CAMERA, None, True),
        frames_key(STATES[:3], CAMERA, None, True),
        frames_key(
            STATES, CameraObservationConfig(frames=2, frame_interval=1, height=0.2), None, True
        ),
        frames_key(STATES, CAMERA, CartPoleParams(pole_half_length=0.6), True),
        frames_key(STATES, CAMERA, None, False),
    ]
    assert key not in others and len(set(others)) == len(others)
