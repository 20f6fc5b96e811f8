"""The rendered camera and the frame stack (real RenderEngineVtk, headless EGL)."""

import numpy as np
import pytest
from pydrake.geometry import SceneGraph
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from systems.perception.camera import (
    AddCartPoleCamera,
    CameraObservationConfig,
    ImageStack,
    rgba_to_grey,
)
from systems.plants.cartpole import CartPoleGeometry, CartPolePlant


def build(config=None, force=0.0):
    builder = DiagramBuilder()
    scene_graph = builder.AddSystem(SceneGraph())
    plant = builder.AddSystem(CartPolePlant())
    source = builder.AddSystem(ConstantVectorSource([force]))
    builder.Connect(source.get_output_port(), plant.get_control_input_port())
    CartPoleGeometry.AddToBuilder(builder, plant.get_state_output_port(), scene_graph)
    camera = AddCartPoleCamera(builder, scene_graph, config)
    stack = builder.AddSystem(ImageStack(config))
    builder.Connect(camera.color_image_output_port(), stack.get_color_image_input_port())
    return builder.Build(), plant, stack


def dark_centroid_column(frame):
    darkness = np.clip(frame.max() - frame, 0, None)
    columns = np.arange(frame.shape[1])
    return float((darkness.sum(axis=0) * columns).sum() / darkness.sum())


def test_the_cart_moves_across_the_image_with_x():
    diagram, plant, stack = build()
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    columns = []
    for x in (-1.5, 0.0, 1.5):
        plant_context.SetContinuousState([x, 0.0, 0.0, 0.0])
        observation = stack.GetOutputPort("observation").Eval(stack.GetMyContextFromRoot(context))
        frame = observation.reshape(CameraObservationConfig().observation_shape)[-1]
        columns.append(dark_centroid_column(frame))
    assert columns[0] < columns[1] - 5 < columns[2] - 10  # left to right, several pixels apart
    assert 0.0 <= observation.min() and observation.max() <= 1.0


def test_stack_repeats_the_first_frame_then_keeps_history():
    diagram, plant, stack = build(force=10.0)  # the cart accelerates: frames differ
    simulator = Simulator(diagram)
    plant.GetMyMutableContextFromRoot(simulator.get_mutable_context()).SetContinuousState(
        [0.0, 2.0, 0.0, 0.0]
    )
    shape = CameraObservationConfig().observation_shape
    stack_context = stack.GetMyContextFromRoot(simulator.get_context())
    first = stack.GetOutputPort("observation").Eval(stack_context).reshape(shape)
    assert np.array_equal(first[0], first[2])  # before any tick: the current frame, tiled
    simulator.AdvanceTo(0.041)  # ticks at 0, 0.02, 0.04
    later = stack.GetOutputPort("observation").Eval(stack_context).reshape(shape)
    assert not np.array_equal(later[0], later[2])  # three different moments


def test_grey_conversion_and_area_downsample():
    rgba = np.zeros((4, 4, 4), dtype=np.uint8)
    rgba[:2, :2, :3] = 255  # one white 2x2 block
    grey = rgba_to_grey(rgba, 2)
    np.testing.assert_allclose(grey, [[1.0, 0.0], [0.0, 0.0]], atol=1e-6)


def test_grey_conversion_is_the_luma_of_each_pixel_block_averaged():
    rgba = np.random.default_rng(0).integers(0, 256, (12, 18, 4), dtype=np.uint8)
    luma = rgba[..., :3].astype(np.float64) @ [0.299, 0.587, 0.114] / 255.0  # alpha ignored
    for factor in (1, 2, 3):
        blocks = luma.reshape(12 // factor, factor, 18 // factor, factor).mean(axis=(1, 3))
        grey = rgba_to_grey(rgba, factor)
        assert grey.dtype == np.float32
        np.testing.assert_allclose(grey, blocks, rtol=1e-6, atol=1e-7)


def test_the_grey_frame_is_formed_once_per_context_and_cannot_be_changed(monkeypatch):
    diagram, plant, stack = build(force=10.0)
    simulator = Simulator(diagram)
    formed = []
    original = ImageStack._frame
    monkeypatch.setattr(
        ImageStack, "_frame", lambda self, context: formed.append(1) or original(self, context)
    )
    stack_context = stack.GetMyContextFromRoot(simulator.get_context())
    stack.GetOutputPort("observation").Eval(stack_context)
    frame = stack.current_frame(stack_context)
    assert len(formed) == 1  # the observation and the frame read one cached value
    with pytest.raises(ValueError, match="read-only"):
        frame[0, 0] = 0.5
    simulator.AdvanceTo(0.021)  # two ticks: each shift and observation share their frame
    assert len(formed) <= 3
    plant.GetMyMutableContextFromRoot(simulator.get_mutable_context()).SetContinuousState(
        [1.0, 0.0, 0.0, 0.0]
    )
    moved = stack.current_frame(stack.GetMyContextFromRoot(simulator.get_context()))
    assert not np.array_equal(moved, frame)  # a new state: a new frame


def _stack_state(stack, context):
    state = context.get_discrete_state()
    return np.concatenate([state.get_vector(i).CopyToVector() for i in range(state.num_groups())])


def test_a_disabled_stack_keeps_its_frames_and_renders_nothing(monkeypatch):
    builder = DiagramBuilder()
    stack = builder.AddSystem(ImageStack())  # no image source at all: a render would raise
    enable = builder.AddSystem(ConstantVectorSource([0.0]))
    builder.Connect(enable.get_output_port(), stack.get_enable_input_port())
    simulator = Simulator(builder.Build())
    stack_context = stack.GetMyContextFromRoot(simulator.get_context())
    before = _stack_state(stack, stack_context)
    simulator.AdvanceTo(0.1)  # five ticks
    assert np.array_equal(_stack_state(stack, stack_context), before)


def test_the_enable_input_stops_and_resumes_the_frames():
    diagram, plant, stack = build(force=10.0)  # unconnected enable: the stack runs
    simulator = Simulator(diagram)
    stack_context = stack.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    simulator.AdvanceTo(0.041)
    running = _stack_state(stack, stack_context)
    stack.get_enable_input_port().FixValue(stack_context, [0.0])
    simulator.AdvanceTo(0.081)
    assert np.array_equal(_stack_state(stack, stack_context), running)
    stack.get_enable_input_port().FixValue(stack_context, [1.0])
    simulator.AdvanceTo(0.121)
    assert not np.array_equal(_stack_state(stack, stack_context), running)


def test_bad_camera_config_raises_naming_the_field():
    with pytest.raises(ValueError, match="downsample"):
        ImageStack(CameraObservationConfig(render_width=100, downsample=3))
    with pytest.raises(ValueError, match="frames"):
        ImageStack(CameraObservationConfig(frames=0))
