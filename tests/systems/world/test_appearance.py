"""The driving world's lighting per episode: the nominal light is the camera's own, a drawn
light changes the picture but not what the label image says, and the same light renders the
same picture."""

import math

import numpy as np
import pytest
from pydrake.geometry import SceneGraph
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from systems.world.appearance import TrackAppearance, TrackAppearanceConfig, set_track_appearance
from systems.world.track import OvalTrack
from systems.world.track_scene import AddOnboardCamera, add_track_scene

TRACK = OvalTrack()


@pytest.fixture(scope="module")
def world():
    builder = DiagramBuilder()
    scene_graph = builder.AddSystem(SceneGraph())
    x, y, heading = TRACK.centreline(np.array([3.0]))
    source = builder.AddSystem(ConstantVectorSource([x[0], y[0], heading[0], 5.0, 0.0, 0.0]))
    geometry = add_track_scene(builder, source.get_output_port(), scene_graph, TRACK)
    camera = AddOnboardCamera(builder, scene_graph, geometry)
    diagram = builder.Build()
    return diagram, scene_graph, camera


def _images(world, context) -> tuple[np.ndarray, np.ndarray]:
    _, _, camera = world
    camera_context = camera.GetMyContextFromRoot(context)
    rgb = np.array(camera.color_image_output_port().Eval(camera_context).data)[..., :3]
    label = np.array(camera.label_image_output_port().Eval(camera_context).data)[..., 0]
    return rgb.astype(float), label.copy()


def test_the_nominal_light_renders_what_the_camera_renders_by_default(world):
    diagram, scene_graph, _ = world
    default = diagram.CreateDefaultContext()
    lit = diagram.CreateDefaultContext()
    set_track_appearance(scene_graph, lit, TrackAppearance())
    np.testing.assert_array_equal(_images(world, default)[0], _images(world, lit)[0])


def test_a_drawn_light_changes_the_picture_not_the_labels_and_repeats_exactly(world):
    diagram, scene_graph, _ = world
    nominal_rgb, nominal_label = _images(world, diagram.CreateDefaultContext())
    config = TrackAppearanceConfig()
    pictures = []
    for seed in (1, 2, 1):
        context = diagram.CreateDefaultContext()
        set_track_appearance(
            scene_graph, context, TrackAppearance.draw(config, np.random.default_rng(seed))
        )
        rgb, label = _images(world, context)
        np.testing.assert_array_equal(label, nominal_label)  # the same scene
        assert np.abs(rgb - nominal_rgb).mean() > 2.0  # another light
        pictures.append(rgb)
    assert np.abs(pictures[0] - pictures[1]).mean() > 1.0
    np.testing.assert_array_equal(pictures[0], pictures[2])  # the same light, the same frame
    # Another context's light is its own: the default context still renders the nominal one.
    np.testing.assert_array_equal(_images(world, diagram.CreateDefaultContext())[0], nominal_rgb)


def test_a_drawn_light_lies_in_the_configured_ranges():
    config = TrackAppearanceConfig()
    rng = np.random.default_rng(5)
    for _ in range(50):
        light = TrackAppearance.draw(config, rng)
        x, y, z = light.sun_direction
        elevation = math.degrees(math.asin(-z / math.sqrt(x * x + y * y + z * z)))
        assert config.sun_elevation_degrees[0] - 1e-9 <= elevation
        assert elevation <= config.sun_elevation_degrees[1] + 1e-9
        assert config.sun_intensity[0] <= light.sun_intensity <= config.sun_intensity[1]
        assert config.fill_intensity[0] <= light.fill_intensity <= config.fill_intensity[1]
        assert all(0.0 <= c <= 1.0 for c in light.sun_colour + light.sky)
        assert light.fill_direction[2] < 0 and light.sun_direction[2] < 0  # both from above


@pytest.mark.parametrize(
    "field, value",
    [
        ("sun_elevation_degrees", [-10.0, 40.0]),
        ("sun_intensity", [1.0, 0.5]),
        ("warmth", [-2.0, 0.0]),
        ("sky_brightness", [0.0, 1.0]),
    ],
)
def test_a_bad_appearance_config_names_its_field(field, value):
    with pytest.raises(ValueError, match=field):
        TrackAppearanceConfig(**{field: value}).validate()
