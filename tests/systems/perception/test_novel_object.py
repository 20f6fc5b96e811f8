"""The novel object: perception-only, labelled, invisible until it appears (render labels)."""

import math

import numpy as np
import pytest
from pydrake.geometry import Role, SceneGraph
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from systems.perception.camera import AddCartPoleCamera
from systems.perception.novel_object import (
    NOVEL_OBJECT_LABEL,
    NovelObject,
    NovelObjectConfig,
    NovelObjectSpec,
)
from systems.plants.cartpole import CartPoleGeometry, CartPolePlant


def build():
    builder = DiagramBuilder()
    scene_graph = builder.AddSystem(SceneGraph())
    plant = builder.AddSystem(CartPolePlant())
    source = builder.AddSystem(ConstantVectorSource([0.0]))
    builder.Connect(source.get_output_port(), plant.get_control_input_port())
    CartPoleGeometry.AddToBuilder(builder, plant.get_state_output_port(), scene_graph)
    novel = NovelObject.AddToBuilder(builder, scene_graph)
    camera = AddCartPoleCamera(builder, scene_graph)
    return builder.Build(), scene_graph, novel, camera


def object_pixels(camera, root_context):
    labels = camera.label_image_output_port().Eval(camera.GetMyContextFromRoot(root_context))
    return int(np.sum(labels.data == int(NOVEL_OBJECT_LABEL)))


def test_object_has_a_perception_role_only():
    _, scene_graph, novel, _ = build()
    inspector = scene_graph.model_inspector()
    geometry = novel._geometry_id
    assert inspector.GetPerceptionProperties(geometry) is not None
    assert inspector.GetIllustrationProperties(geometry) is None
    assert inspector.GetProximityProperties(geometry) is None
    assert scene_graph.model_inspector().NumGeometriesWithRole(Role.kProximity) == 0


def test_no_object_pixels_before_it_appears_and_many_after():
    diagram, _, novel, camera = build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    spec = NovelObjectSpec("box", 0.5, 0.1, np.array([0.8, -0.5, 0.5]))
    novel.configure(context, spec, appear_time=0.1)
    seen_before = []
    for t in (0.0, 0.04, 0.08):
        simulator.AdvanceTo(t)
        seen_before.append(object_pixels(camera, context))
    simulator.AdvanceTo(0.12)
    assert seen_before == [0, 0, 0]
    assert object_pixels(camera, context) > 20


def test_training_runs_never_contain_the_object():
    diagram, _, novel, camera = build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    novel.configure(context, None, math.inf)
    for step in range(10):
        simulator.AdvanceTo(0.02 * step)
        assert object_pixels(camera, context) == 0


def test_larger_objects_cover_more_pixels_and_config_is_checked():
    diagram, _, novel, camera = build()
    counts = []
    for size in (0.2, 0.6):
        context = diagram.CreateDefaultContext()
        novel.configure(context, NovelObjectSpec("sphere", size, 0.3, np.array([0, -1, 0.5])), 0.0)
        counts.append(object_pixels(camera, context))
    assert 0 < counts[0] < counts[1]
    with pytest.raises(ValueError, match="shapes"):
        NovelObjectSpec.draw(NovelObjectConfig(shapes=["cone"]), np.random.default_rng(0))
