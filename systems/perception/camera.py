"""The camera of the partially observable cart-pole: a rendered third-person view, frame-stacked.

``AddCartPoleCamera`` adds a ``RenderEngineVtk`` renderer (headless EGL by default) to a
SceneGraph and a fixed ``RgbdSensor`` looking at the rail from the side. ``ImageStack`` turns the
colour image into the policy's observation: grayscale (ITU-R BT.601 luma, in [0, 1]), an
integer-factor area downsample, and the last ``frames`` frames stacked so that a network can
infer the velocities a single frame does not show.

Timing: ``ImageStack``'s ``observation`` output is a direct feedthrough of the current image plus
the previous ``frames - 1`` frames kept in discrete state (shifted by a periodic update at the
control period), so a policy deciding at ``t_k`` sees the frame of ``x(t_k)``. The renderer runs
once per tick: Drake caches the image per context, and ``ImageStack`` its grayscale frame (the
observation and the shift both read it).
"""

import dataclasses
import functools
import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    ClippingRange,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    RenderCameraCore,
    RenderEngineVtkParams,
    SceneGraph,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import DiagramBuilder, EventStatus, LeafSystem, ValueProducer
from pydrake.systems.sensors import CameraInfo, ImageRgba8U, RgbdSensor

from systems.perception.rasterizer import MakeCallerThreadRenderEngineVtk
from systems.validation import check_between, check_positive

RENDERER_NAME = "cartpole_vtk"
"""Name of the renderer the camera uses."""


@dataclasses.dataclass
class CameraObservationConfig:
    """The third-person camera and the observation it makes.

    Attributes:
        render_width: Rendered image width (pixels).
        render_height: Rendered image height (pixels).
        downsample: Integer area-averaging factor from render to observation size.
        frames: Frames stacked in the observation.
        frame_interval: Control ticks between stacked frames (1: consecutive ticks). A wider
            spacing makes the motion between frames span more pixels, so velocities read
            better from small images.
        fov_y_degrees: Vertical field of view.
        distance: Camera distance from the rail's centre (m), looking along +y.
        height: Camera height (m).
        backend: VTK backend: ``"EGL"`` (headless) or ``""`` (VTK's default).
        background_grey: Clear colour (grey level in [0, 1]).
        period: Control period (s): when the stack shifts.
        pole_radius: Radius of the pole as drawn for this camera (m; no physics). At 64 px
            across the rail a 0.04 m pole is under one pixel wide.
    """

    render_width: int = 128  # renders in a few ms with software EGL
    render_height: int = 64
    downsample: int = 2  # 64 x 32 observation frames
    frames: int = 3  # two differences: velocity and acceleration cues
    frame_interval: int = 1  # consecutive ticks
    fov_y_degrees: float = 40.0  # with 2:1 pixels, about +-2.9 m of rail at 4.5 m
    distance: float = 4.5
    height: float = 0.45  # level with the middle of the pole
    backend: str = "EGL"
    background_grey: float = 0.85  # light background: dark cart and pole stand out
    period: float = 0.02
    pole_radius: float = 0.04

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        for name in ("render_width", "render_height", "downsample", "frames", "frame_interval"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"CameraObservationConfig.{name} must be a positive integer")
        if self.render_width % self.downsample or self.render_height % self.downsample:
            raise ValueError(
                "CameraObservationConfig.downsample must divide render_width and render_height"
            )
        if not 1.0 < self.fov_y_degrees < 170.0:
            raise ValueError("CameraObservationConfig.fov_y_degrees must lie in (1, 170)")
        if not (math.isfinite(self.period) and self.period > 0):
            raise ValueError("CameraObservationConfig.period must be finite and > 0")
        check_positive("CameraObservationConfig", distance=self.distance)
        check_between("CameraObservationConfig", -10.0, 10.0, height=self.height)
        check_between("CameraObservationConfig", 0.0, 1.0, background_grey=self.background_grey)
        if not (math.isfinite(self.pole_radius) and 0 < self.pole_radius < 0.5):
            raise ValueError("CameraObservationConfig.pole_radius must lie in (0, 0.5) m")

    @property
    def frame_shape(self) -> tuple[int, int]:
        """(height, width) of one observation frame."""
        return self.render_height // self.downsample, self.render_width // self.downsample

    @property
    def observation_shape(self) -> tuple[int, int, int]:
        """(frames, height, width) of the stacked observation."""
        return (self.frames, *self.frame_shape)


def camera_pose(config: CameraObservationConfig) -> RigidTransform:
    """World pose of the camera body: at ``(0, -distance, height)``, looking along +y.

    Drake's camera frame looks along its +z with +x right and +y down.
    """
    rotation = RotationMatrix(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]))
    return RigidTransform(rotation, [0.0, -config.distance, config.height])


def AddCartPoleCamera(  # noqa: N802 (Drake naming)
    builder: DiagramBuilder, scene_graph: SceneGraph, config: CameraObservationConfig | None = None
) -> RgbdSensor:
    """Adds the renderer (if missing) and the sensor; connects the sensor to the SceneGraph.

    Returns the ``RgbdSensor`` (named ``camera``; ports ``color_image``, ``label_image``).
    """
    config = CameraObservationConfig() if config is None else config
    config.validate()
    if not scene_graph.HasRenderer(RENDERER_NAME):
        grey = config.background_grey
        params = RenderEngineVtkParams(backend=config.backend, default_clear_color=[grey] * 3)
        scene_graph.AddRenderer(RENDERER_NAME, MakeCallerThreadRenderEngineVtk(params))
    intrinsics = CameraInfo(
        width=config.render_width,
        height=config.render_height,
        fov_y=math.radians(config.fov_y_degrees),
    )
    core = RenderCameraCore(RENDERER_NAME, intrinsics, ClippingRange(0.1, 20.0), RigidTransform())
    sensor = RgbdSensor(
        parent_id=scene_graph.world_frame_id(),
        X_PB=camera_pose(config),
        color_camera=ColorRenderCamera(core, show_window=False),
        depth_camera=DepthRenderCamera(core, DepthRange(0.1, 19.9)),
    )
    builder.AddNamedSystem("camera", sensor)
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    return sensor


_LUMA = (0.299, 0.587, 0.114)
"""ITU-R BT.601 luma weights of red, green and blue."""


def rgba_to_grey(rgba: np.ndarray, downsample: int) -> np.ndarray:
    """``(H, W, 4)`` uint8 -> ``(H / d, W / d)`` float32 luma in [0, 1], area-averaged.

    The luma of every pixel in one product with the weights, then the ``d x d`` block means
    as two products with averaging matrices (numpy's strided reductions cost three times as
    much at the camera's size); the same values to float rounding."""
    height, width = rgba.shape[:2]
    grey = (rgba.reshape(-1, 4).astype(np.float32) @ _luma_weights()).reshape(height, width)
    rows, columns = _block_means(height, width, downsample)
    return rows @ grey @ columns


@functools.cache
def _luma_weights() -> np.ndarray:
    """The luma weights of RGBA bytes, scaled to [0, 1] (alpha weighs nothing)."""
    weights = np.array([*_LUMA, 0.0], dtype=np.float32) * np.float32(1.0 / 255.0)
    weights.setflags(write=False)
    return weights


@functools.cache
def _block_means(height: int, width: int, downsample: int) -> tuple[np.ndarray, np.ndarray]:
    """``(rows, columns)`` with ``rows @ image @ columns`` the means of the image's
    ``downsample x downsample`` blocks."""
    if height % downsample or width % downsample:
        raise ValueError(
            f"an image of {height}x{width} pixels does not split into {downsample}x{downsample}"
            " blocks"
        )
    share = np.full((1, downsample), 1.0 / downsample, dtype=np.float32)
    rows = np.kron(np.eye(height // downsample, dtype=np.float32), share)
    columns = np.ascontiguousarray(np.kron(np.eye(width // downsample, dtype=np.float32), share).T)
    rows.setflags(write=False)
    columns.setflags(write=False)
    return rows, columns


class ImageStack(LeafSystem):
    """Colour image -> stacked grayscale observation (``frames x H x W``, flattened).

    Input port ``color_image`` (``ImageRgba8U``); output ports ``frame`` (``H * W``, the
    current grayscale frame, what a logger records) and ``observation``, oldest frame first:
    at tick ``k`` the frames of ticks ``k - (frames - 1) * frame_interval, ..., k -
    frame_interval, k``. Ticks before the first repeat the first frame (no black frames at
    t = 0). The discrete state keeps the last ``(frames - 1) * frame_interval`` frames.

    With ``state_size``, an input port ``state`` of that size: while it is non-finite the
    frame is all NaN (whatever was rendered), so the stack carries the fault for its whole span
    and the policy reports infinite uncertainty.

    An optional input port ``enable`` (1; the switch's ``observation_enable``): while it is
    connected and below 0.5 the stack keeps its frames and pulls no image, so the renderer
    does not draw frames nobody reads (after the expert has taken over for good).
    """

    def __init__(
        self, config: CameraObservationConfig | None = None, state_size: int | None = None
    ) -> None:
        super().__init__()
        self.config = CameraObservationConfig() if config is None else config
        self.config.validate()
        height, width = self.config.frame_shape
        self._frame_size = height * width
        self._image_port = self.DeclareAbstractInputPort(
            "color_image", AbstractValue.Make(ImageRgba8U())
        )
        self._state_port = (
            None if state_size is None else self.DeclareVectorInputPort("state", state_size)
        )
        self._enable_port = self.DeclareVectorInputPort("enable", 1)
        # The previous (frames - 1) * interval frames, oldest first, and a flag "has history".
        self._history_frames = max((self.config.frames - 1) * self.config.frame_interval, 1)
        sources = {self._image_port.ticket()}
        if self._state_port is not None:
            sources.add(self._state_port.ticket())
        self._frame_cache = self.DeclareCacheEntry(
            "current grayscale frame",
            ValueProducer(
                allocate=AbstractValue.Make(np.zeros(self.config.frame_shape, np.float32)).Clone,
                calc=self._calc_frame,
            ),
            prerequisites_of_calc=sources,
        )
        self._history_index = self.DeclareDiscreteState(self._history_frames * self._frame_size)
        self._flag_index = self.DeclareDiscreteState(1)
        self.DeclareVectorOutputPort(
            "frame",
            self._frame_size,
            lambda context, output: output.SetFromVector(self.current_frame(context).reshape(-1)),
            prerequisites_of_calc={self._frame_cache.ticket()},
        )
        self.DeclareVectorOutputPort(
            "observation",
            self.config.frames * self._frame_size,
            self._calc_observation,
            prerequisites_of_calc={self.all_sources_ticket()},
        )
        self.DeclarePeriodicDiscreteUpdateEvent(self.config.period, 0.0, self._shift)

    def get_color_image_input_port(self):
        """The colour image input."""
        return self._image_port

    def current_frame(self, context) -> np.ndarray:
        """The current image as an observation frame ``(H, W)`` (cached per context: do not
        modify it)."""
        return self._frame_cache.Eval(context)

    def _calc_frame(self, context, value) -> None:
        frame = self._frame(context)
        frame.setflags(write=False)  # shared by every reader of this context
        value.set_value(frame)

    def _frame(self, context) -> np.ndarray:
        image = self._image_port.Eval(context)
        expected = (self.config.render_height, self.config.render_width)
        if (image.height(), image.width()) != expected:
            raise ValueError(
                f"ImageStack input color_image is {image.height()}x{image.width()}, "
                f"expected {expected[0]}x{expected[1]}"
            )
        frame = rgba_to_grey(image.data, self.config.downsample)
        if self._state_port is not None and not np.all(np.isfinite(self._state_port.Eval(context))):
            frame = np.full_like(frame, np.nan)
        return frame

    def _history(self, context, frame: np.ndarray) -> np.ndarray:
        """The kept frames ``(history_frames, H * W)``, oldest first."""
        if context.get_discrete_state(self._flag_index).GetAtIndex(0) < 0.5:
            return np.tile(frame, (self._history_frames, 1))
        return (
            context.get_discrete_state(self._history_index)
            .value()
            .reshape(self._history_frames, self._frame_size)
        )

    def _stack(self, context) -> np.ndarray:
        frame = self.current_frame(context).reshape(-1)
        if self.config.frames == 1:
            return frame
        kept = self._history(context, frame)[:: self.config.frame_interval]
        return np.concatenate([kept.reshape(-1), frame])

    def _calc_observation(self, context, output) -> None:
        output.SetFromVector(self._stack(context))

    def get_enable_input_port(self):
        """Optional: while connected and < 0.5 the stack is frozen and pulls no image."""
        return self._enable_port

    def _shift(self, context, discrete_state) -> EventStatus:
        if self._enable_port.HasValue(context) and self._enable_port.Eval(context)[0] < 0.5:
            return EventStatus.DidNothing()
        if self.config.frames > 1:
            frame = self.current_frame(context).reshape(-1)
            history = np.concatenate([self._history(context, frame)[1:], frame[None]])
            discrete_state.get_mutable_vector(self._history_index).SetFromVector(
                history.reshape(-1)
            )
        discrete_state.get_mutable_vector(self._flag_index).SetAtIndex(0, 1.0)
        return EventStatus.Succeeded()


__all__ = [
    "AddCartPoleCamera",
    "CameraObservationConfig",
    "ImageStack",
    "RENDERER_NAME",
    "camera_pose",
    "rgba_to_grey",
]
