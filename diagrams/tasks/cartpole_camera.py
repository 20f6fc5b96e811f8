"""The camera observation of the partially observable cart-pole, in the loop and offline.

``CartPoleCameraObservation`` is the observation box of the vision experiment: a ``Diagram`` with
input ``state`` and output ``observation`` (like the task's state observation), so it drops into
``MakeHybridDiagram`` unchanged. Inside it the cart-pole's geometry is registered with
its own ``SceneGraph``, a fixed ``RgbdSensor`` renders it with ``RenderEngineVtk`` (EGL,
headless), and ``ImageStack`` turns the colour image into the stacked grayscale frames. It also
carries the ``NovelObject`` (perception role only), configured per rollout.

Offline, ``stack_frames`` stacks frames rendered from recorded states (the camera job's
``render_frames``) exactly as ``ImageStack`` does in the loop, so expert demonstrations recorded
with the state observation become image demonstrations without running the expert again.
"""

import numpy as np
from pydrake.geometry import SceneGraph
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import PassThrough

from systems.perception.camera import AddCartPoleCamera, CameraObservationConfig, ImageStack
from systems.perception.novel_object import NOVEL_OBJECT_LABEL, NovelObject, NovelObjectSpec
from systems.plants.cartpole import CartPoleGeometry, CartPoleParams


class CartPoleCameraObservation(Diagram):
    """Input ``state`` (4) -> rendered, stacked grayscale frames on output ``observation``.

    Output ports: ``observation`` (``frames * H * W``, oldest frame first; see ``ImageStack``),
    ``label_image`` (the sensor's render labels, for checks) and ``frame`` (``H * W``, the
    current grayscale frame). The expert keeps reading the full state: only the learner sees
    this. Optional input ``enable`` (1, ``ImageStack``'s): below 0.5 no frames are rendered
    into the stack.

    Args:
        camera: Camera and observation settings.
        plant_params: The cart-pole's dimensions (the pole's drawn length).
        with_novel_object: Adds the ``NovelObject`` (parked out of view until configured).
    """

    def __init__(
        self,
        camera: CameraObservationConfig | None = None,
        plant_params: CartPoleParams | None = None,
        with_novel_object: bool = True,
    ) -> None:
        super().__init__()
        self.camera_config = CameraObservationConfig() if camera is None else camera
        self.camera_config.validate()
        builder = DiagramBuilder()
        scene_graph = builder.AddNamedSystem("scene_graph", SceneGraph())
        state = builder.AddNamedSystem("state", PassThrough(4))
        CartPoleGeometry.AddToBuilder(
            builder,
            state.get_output_port(),
            scene_graph,
            plant_params,
            pole_radius=self.camera_config.pole_radius,
        )
        self.novel_object = (
            NovelObject.AddToBuilder(builder, scene_graph) if with_novel_object else None
        )
        self.sensor = AddCartPoleCamera(builder, scene_graph, self.camera_config)
        self.image_stack = builder.AddNamedSystem(
            "image_stack", ImageStack(self.camera_config, state_size=4)
        )
        builder.Connect(state.get_output_port(), self.image_stack.GetInputPort("state"))
        builder.Connect(
            self.sensor.color_image_output_port(), self.image_stack.get_color_image_input_port()
        )
        builder.ExportInput(state.get_input_port(), "state")
        builder.ExportInput(self.image_stack.get_enable_input_port(), "enable")
        builder.ExportOutput(self.image_stack.GetOutputPort("observation"), "observation")
        builder.ExportOutput(self.sensor.label_image_output_port(), "label_image")
        builder.ExportOutput(self.image_stack.GetOutputPort("frame"), "frame")
        builder.BuildInto(self)
        self.set_name("camera_observation")

    @property
    def observation_shape(self) -> tuple[int, int, int]:
        """``(frames, H, W)`` of the observation."""
        return self.camera_config.observation_shape

    def configure_novel_object(
        self, root_context, spec: NovelObjectSpec | None, appear_time: float
    ) -> None:
        """Sets the rollout's novel object (``None``: none) in the root context."""
        if self.novel_object is None:
            if spec is None:
                return
            raise ValueError("this CartPoleCameraObservation was built without a novel object")
        self.novel_object.configure(root_context, spec, appear_time)

    def current_frame(self, root_context) -> np.ndarray:
        """The frame ``(H, W)`` of the current state (what the newest stack entry holds)."""
        return self.image_stack.current_frame(self.image_stack.GetMyContextFromRoot(root_context))

    def novel_object_pixels(self, root_context) -> int:
        """Number of pixels of the current image that show the novel object."""
        labels = self.GetOutputPort("label_image").Eval(self.GetMyContextFromRoot(root_context))
        return int(np.count_nonzero(labels.data == int(NOVEL_OBJECT_LABEL)))


def stack_indices(episodes: np.ndarray, frames: int, interval: int = 1) -> np.ndarray:
    """``(S, frames)`` indices of each sample's stack, oldest first, as ``ImageStack`` builds it.

    Samples are consecutive control ticks of their episode, in order. At the ``k``-th tick of
    an episode the stack holds ticks ``k - (frames - 1) * interval, ..., k - interval, k``,
    where ticks before the first repeat the first one (``ImageStack`` repeats the current frame
    before its first shift).
    """
    episodes = np.asarray(episodes)
    count = len(episodes)
    starts = np.ones(count, dtype=bool)
    starts[1:] = episodes[1:] != episodes[:-1]
    first = np.maximum.accumulate(np.where(starts, np.arange(count), 0))
    offsets = np.arange(frames - 1, -1, -1) * interval
    return np.maximum(np.arange(count)[:, None] - offsets[None, :], first[:, None])


def stack_frames(
    frames: np.ndarray, episodes: np.ndarray, count: int, interval: int = 1
) -> np.ndarray:
    """Observations ``(S, count, H, W)`` from frames ``(S, H, W)`` (see ``stack_indices``)."""
    return frames[stack_indices(episodes, count, interval)]


__all__ = [
    "CartPoleCameraObservation",
    "stack_frames",
    "stack_indices",
]
