"""The obstacle that appears ahead of the car: hidden until the car is within its distance,
then in its place in the camera's label image and on its ``obstacle`` output, in its colour."""

import numpy as np
import pytest
from pydrake.geometry import SceneGraph
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from systems.world.track import OvalTrack
from systems.world.track_obstacle import TrackObstacle, TrackObstacleConfig, TrackObstacleSpec
from systems.world.track_scene import OBSTACLE_LABEL, AddOnboardCamera, add_track_scene

TRACK = OvalTrack()


class _World:
    """The track, the car at a chosen state, the obstacle and the onboard camera."""

    def __init__(self) -> None:
        builder = DiagramBuilder()
        scene_graph = builder.AddSystem(SceneGraph())
        self.source = builder.AddSystem(ConstantVectorSource(np.zeros(6)))
        state = self.source.get_output_port()
        geometry = add_track_scene(builder, state, scene_graph, TRACK)
        self.obstacle = TrackObstacle.AddToBuilder(builder, state, scene_graph, TRACK)
        self.camera = AddOnboardCamera(builder, scene_graph, geometry)
        self.diagram = builder.Build()
        self.context = self.diagram.CreateDefaultContext()

    def at(self, arc_length: float) -> None:
        x, y, heading = TRACK.centreline(np.array([arc_length]))
        state = np.array([x[0], y[0], heading[0], 5.0, 0.0, 0.0])
        source_context = self.source.GetMyMutableContextFromRoot(self.context)
        self.source.get_mutable_source_value(source_context).SetFromVector(state)

    def seen(self) -> tuple[np.ndarray, np.ndarray]:
        """The obstacle's pixels and the camera's colour image."""
        context = self.camera.GetMyContextFromRoot(self.context)
        rgb = np.array(self.camera.color_image_output_port().Eval(context).data)[..., :3]
        label = np.array(self.camera.label_image_output_port().Eval(context).data)[..., 0]
        return label == int(OBSTACLE_LABEL), rgb.astype(float)

    def told(self) -> np.ndarray:
        port = self.obstacle.get_obstacle_output_port()
        return port.Eval(self.obstacle.GetMyContextFromRoot(self.context))


def _cone(arc_length: float = 20.0, appear_distance: float = 10.0) -> TrackObstacleSpec:
    return TrackObstacleSpec("cone", 0.25, 0.5, [1.0, 0.4, 0.0], arc_length, 0.2, appear_distance)


@pytest.fixture(scope="module")
def world() -> _World:
    return _World()


def test_without_an_obstacle_nothing_is_seen_or_told(world):
    world.obstacle.configure(world.context, None)
    for arc_length in (5.0, 12.0, 19.0):
        world.at(arc_length)
        assert not world.seen()[0].any()
        np.testing.assert_array_equal(world.told(), np.zeros(4))


def test_it_appears_at_its_distance_and_stays_until_half_a_lap_behind(world):
    spec = _cone()
    world.obstacle.configure(world.context, spec)
    world.at(spec.arc_length - spec.appear_distance - 1.0)  # 11 m before it: not yet
    assert not world.seen()[0].any() and world.told()[3] == 0.0
    world.at(spec.arc_length - spec.appear_distance + 1.0)  # 9 m before it
    pixels, _ = world.seen()
    assert pixels.any()  # a few pixels 9 m ahead, on the bend
    x, y, _ = TRACK.centreline(np.array([spec.arc_length]), spec.offset)
    np.testing.assert_allclose(world.told(), [x[0], y[0], spec.radius, 1.0])
    world.at(spec.arc_length + 5.0)  # passed: still there (behind the camera)
    assert world.told()[3] == 1.0
    world.at(spec.arc_length + TRACK.length / 2.0 + 1.0)  # passed it by over half a lap
    assert world.told()[3] == 0.0


def test_an_obstacle_across_the_lap_start_appears_across_it(world):
    world.obstacle.configure(world.context, _cone(arc_length=2.0, appear_distance=8.0))
    world.at(TRACK.length - 4.0)  # 6 m before it, on the lap before
    assert world.told()[3] == 1.0 and world.seen()[0].any()


@pytest.mark.parametrize("shape", ["cone", "barrel", "block"])
def test_every_shape_renders_in_its_colour(world, shape):
    spec = TrackObstacleSpec(shape, 0.25, 0.5, [0.1, 0.3, 0.9], 20.0, 0.0, 10.0)
    world.obstacle.configure(world.context, spec)
    world.at(15.0)
    pixels, rgb = world.seen()
    assert pixels.sum() > 50
    red, green, blue = rgb[pixels].mean(0)
    assert blue > 1.5 * green > 1.5 * red  # the drawn blue, not the default orange


def test_a_drawn_obstacle_lies_in_the_configured_ranges():
    config = TrackObstacleConfig()
    rng = np.random.default_rng(4)
    for _ in range(20):
        spec = TrackObstacleSpec.draw(config, rng, 30.0, 12.0)
        assert spec.shape in config.shapes and spec.colour in config.colours
        assert config.radius_range[0] <= spec.radius <= config.radius_range[1]
        assert config.height_range[0] <= spec.height <= config.height_range[1]
        assert config.offset_range[0] <= spec.offset <= config.offset_range[1]
        assert (spec.arc_length, spec.appear_distance) == (30.0, 12.0)


@pytest.mark.parametrize(
    "field, value",
    [
        ("shapes", ["pyramid"]),
        ("radius_range", [0.0, 0.2]),
        ("offset_range", [0.5, -0.5]),
        ("colours", [[1.0, 2.0, 0.0]]),
    ],
)
def test_a_bad_config_names_its_field(field, value):
    config = TrackObstacleConfig(**{field: value})
    with pytest.raises(ValueError, match=field):
        config.validate()
