"""The driving world as the onboard camera sees it: repeating textures, the camera's mount,
surfaces that never share a depth, and the obstacle's colour."""

import json

import numpy as np
import pytest
from pydrake.geometry import SceneGraph
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from systems.world.track import OvalTrack
from systems.world.track_scene import (
    BODY_ORIGIN_HEIGHT,
    CAR_BODY,
    GROUND_CLEARANCE,
    OBSTACLE_LABEL,
    TRACK_LABEL,
    AddOnboardCamera,
    add_track_scene,
    onboard_camera_pose,
    write_track_meshes,
)

TRACK = OvalTrack()


class _Camera:
    """The onboard camera's colour and label images with the car on the centreline."""

    def __init__(self, obstacles=()) -> None:
        builder = DiagramBuilder()
        scene_graph = builder.AddSystem(SceneGraph())
        self.source = builder.AddSystem(ConstantVectorSource(np.zeros(6)))
        geometry = add_track_scene(
            builder, self.source.get_output_port(), scene_graph, TRACK, obstacles
        )
        self.camera = AddOnboardCamera(builder, scene_graph, geometry)
        self.diagram = builder.Build()
        self.context = self.diagram.CreateDefaultContext()

    def images(self, arc_length: float) -> tuple[np.ndarray, np.ndarray]:
        x, y, heading = TRACK.centreline(np.array([arc_length]))
        state = np.array([x[0], y[0], heading[0], 5.0, 0.0, 0.0])
        source_context = self.source.GetMyMutableContextFromRoot(self.context)
        self.source.get_mutable_source_value(source_context).SetFromVector(state)
        context = self.camera.GetMyContextFromRoot(self.context)
        rgb = np.array(self.camera.color_image_output_port().Eval(context).data)[..., :3]
        label = np.array(self.camera.label_image_output_port().Eval(context).data)[..., 0]
        return rgb.astype(float), label


@pytest.fixture(scope="module")
def camera() -> _Camera:
    return _Camera()


def _along_view_texture(rgb: np.ndarray, label: np.ndarray) -> float:
    """Mean change between vertically adjacent dirt pixels (the direction of travel in the
    image's lower half): a texture clamped to its edge colour is streaked along the track,
    so this change vanishes."""
    dirt = (label[1:] == int(TRACK_LABEL)) & (label[:-1] == int(TRACK_LABEL))
    return float(np.abs(np.diff(rgb, axis=0)).sum(-1)[dirt].mean())


def test_the_dirt_texture_repeats_along_the_whole_lap(camera):
    near_start = _along_view_texture(*camera.images(1.0))
    assert near_start > 2.0  # the texture's speckle seen going away from the camera
    for arc_length in (20.0, 45.0, TRACK.length - 0.5):
        assert _along_view_texture(*camera.images(arc_length)) > 0.5 * near_start, arc_length


def test_the_ground_meshes_repeat_their_textures_and_leave_the_dirt_to_the_dirt():
    meshes = write_track_meshes(TRACK)
    half = TRACK.half_width
    for name in ("dirt", "grass"):
        document = json.loads(meshes[name].read_text())
        sampler = document["samplers"][0]
        assert (sampler["wrapS"], sampler["wrapT"]) == (10497, 10497)  # REPEAT
        assert (sampler["minFilter"], sampler["magFilter"]) == (9729, 9729)  # LINEAR, no mipmaps
        data = meshes[name].with_suffix(".bin").read_bytes()
        count = document["accessors"][0]["count"]
        file_points = np.frombuffer(data[: 12 * count], np.float32).reshape(-1, 3)
        x, height, minus_y = file_points.T  # glTF is y-up
        np.testing.assert_allclose(height, 0.0)  # on the ground
        x, y = x.astype(float), -minus_y.astype(float)
        infield_centre = (np.abs(y) < 1e-5) & (np.abs(x) <= TRACK.half_straight + 1e-5)
        lateral = np.abs(TRACK.lateral(x[~infield_centre], y[~infield_centre]))
        if name == "dirt":
            assert not infield_centre.any() and lateral.max() < half + 1e-4
        else:  # the grass surrounds the band, so no pixel sees both at one depth
            assert infield_centre.any() and lateral.min() > half - 1e-4


def test_the_camera_sits_above_the_body_at_the_reference_offset():
    camera_height = BODY_ORIGIN_HEIGHT + onboard_camera_pose().translation()[2]
    assert onboard_camera_pose().translation()[2] == pytest.approx(0.22)
    assert camera_height > GROUND_CLEARANCE + CAR_BODY[2]  # over the box's top


def test_an_obstacle_ahead_renders_orange():
    x, y, _ = TRACK.centreline(np.array([8.0]))
    rgb, label = _Camera([[x[0], y[0]]]).images(1.0)
    seen = label == int(OBSTACLE_LABEL)
    assert seen.sum() > 20
    red, green, blue = rgb[seen].mean(0)
    assert red > 120 and red > 1.8 * green and green > 1.8 * blue  # orange, not brown
