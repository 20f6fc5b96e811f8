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


def test_subsampled_demonstrations_render_only_the_frames_their_stacks_hold(tmp_path, monkeypatch):
    import types

    from diagrams.experiments.vision import frames as frames_module
    from diagrams.experiments.vision.config import CartPoleVisionConfig
    from diagrams.experiments.vision.learners import image_observations
    from diagrams.tasks.cartpole_camera import stack_frames

    rng = np.random.default_rng(3)
    episodes = np.repeat([0, 1], [13, 9])
    states = np.column_stack(
        [rng.uniform(-1, 1, 22), np.zeros(22), rng.uniform(-3, 3, 22), np.zeros(22)]
    )
    demonstrations = types.SimpleNamespace(states=states, episodes=episodes)
    config = CartPoleVisionConfig(output_dir=str(tmp_path), workers=1)
    config.camera.frames, config.camera.frame_interval = 3, 2
    every = render_frames(states, config.camera, config.plant, progress=False).frames
    rendered = []
    real = frames_module.render_frames

    def counting(states, *args, **kwargs):
        rendered.append(len(states))
        return real(states, *args, **kwargs)

    monkeypatch.setattr(frames_module, "render_frames", counting)
    for subsample in (1, 2, 3):
        observations, with_object = image_observations(
            demonstrations, config, False, f"demo_{subsample}", subsample
        )
        expected = stack_frames(every, episodes, 3, 2)[::subsample]
        np.testing.assert_array_equal(observations, expected)  # what the loop's stack holds
        assert with_object == 0
    # Every other tick with an even frame spacing needs only every other tick of each episode
    # (the second episode starts on an odd tick: its first frame and odd ticks 1, 3, 5, 7).
    assert rendered[:2] == [22, 7 + 5]
    assert rendered[2] < 22
