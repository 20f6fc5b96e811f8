"""An obstacle that appears on the track ahead of the car: a cone, a barrel or a cinder block.

``TrackObstacle`` registers one geometry on its own SceneGraph frame with a perception role (its
own ``OBSTACLE_LABEL``, so a label image tells which pixels show it), a proximity role (the car
may not touch it) and an illustration role (Meshcat). Until the car comes within
``appear_distance`` of it along the track, the frame is parked far below the ground, outside
every view; from then on it stands at its place. Its place, size and the distance at which it
appears are numeric parameters, and its shape and colour are set in the context
(``SceneGraph.ChangeShape`` and a replaced perception role), so a rollout draws a new obstacle
without rebuilding the diagram. The output ``obstacle`` tells an expert where it is once it
has appeared: ``[x, y, radius, visible]``, the cost's input.
"""

import dataclasses
import math

import numpy as np
from pydrake.common import MemoryFile
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    Box,
    Cylinder,
    FramePoseVector,
    GeometryFrame,
    GeometryInstance,
    InMemoryMesh,
    MakePhongIllustrationProperties,
    Mesh,
    PerceptionProperties,
    ProximityProperties,
    Rgba,
    SceneGraph,
)
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem

from systems.perception.roles import replace_perception
from systems.world.track import OvalTrack
from systems.world.track_scene import OBSTACLE_COLOUR, OBSTACLE_LABEL, OBSTACLE_SHAPE

PARKED_POSITION = np.array([0.0, 0.0, -100.0])
"""Where the obstacle waits before it appears: far below every camera's view."""

SHAPES = ("cone", "barrel", "block")

CONE_SIDES = 24  # facets round the cone: a 0.25 m base is round to under 1 mm

OBSTACLE_SIZE = 4
"""The length of the ``obstacle`` output: ``[x, y, radius, visible]``."""


def _srgb_to_linear(channel: float) -> float:
    """One sRGB channel in ``[0, 1]`` as the renderer's linear value (IEC 61966-2-1)."""
    if channel <= 0.04045:
        return channel / 12.92
    return ((channel + 0.055) / 1.055) ** 2.4


@dataclasses.dataclass
class TrackObstacleConfig:
    """The distribution obstacles are drawn from.

    Attributes:
        shapes: Shapes to choose from (``cone``, ``barrel``, ``block``).
        radius_range: Footprint radius (m): a cone's base, a barrel's, half a block's side.
        height_range: Height (m).
        colours: sRGB colours in ``[0, 1]`` to choose from (a cone's orange, a barrel's blue
            and white, a block's grey).
        offset_range: Lateral offset from the centreline (m, outward positive: to the right
            of a car going round).
    """

    shapes: list[str] = dataclasses.field(default_factory=lambda: list(SHAPES))
    radius_range: list[float] = dataclasses.field(default_factory=lambda: [0.15, 0.3])
    height_range: list[float] = dataclasses.field(default_factory=lambda: [0.3, 0.7])
    colours: list[list[float]] = dataclasses.field(
        default_factory=lambda: [[1.0, 0.4, 0.0], [0.1, 0.3, 0.9], [0.95, 0.95, 0.95], [0.5] * 3]
    )
    offset_range: list[float] = dataclasses.field(default_factory=lambda: [-0.6, 0.6])

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        owner = "TrackObstacleConfig"
        if not self.shapes or any(shape not in SHAPES for shape in self.shapes):
            raise ValueError(f"{owner}.shapes must be a non-empty subset of {SHAPES}")
        for name in ("radius_range", "height_range", "offset_range"):
            low, high = getattr(self, name)
            if not (math.isfinite(low) and math.isfinite(high) and low <= high):
                raise ValueError(f"{owner}.{name} must be [low, high] with low <= high")
        if self.radius_range[0] <= 0 or self.height_range[0] <= 0:
            raise ValueError(f"{owner}.radius_range and height_range must be > 0")
        if not self.colours or any(
            len(colour) != 3 or not all(0.0 <= c <= 1.0 for c in colour) for colour in self.colours
        ):
            raise ValueError(f"{owner}.colours must be sRGB triples in [0, 1]")


@dataclasses.dataclass
class TrackObstacleSpec:
    """One obstacle: its shape, size, colour, place on the track and when it appears.

    Attributes:
        shape: ``cone``, ``barrel`` or ``block``.
        radius: Footprint radius (m).
        height: Height (m).
        colour: sRGB in ``[0, 1]``.
        arc_length: Its place along the centreline (m).
        offset: Its lateral offset (m, outward positive: to the right of a car going round).
        appear_distance: It appears once the car is this far before it along the track (m).
    """

    shape: str
    radius: float
    height: float
    colour: list[float]
    arc_length: float
    offset: float
    appear_distance: float

    @staticmethod
    def draw(
        config: TrackObstacleConfig,
        rng: np.random.Generator,
        arc_length: float,
        appear_distance: float,
    ) -> "TrackObstacleSpec":
        """A random obstacle from ``config`` at ``arc_length``, appearing ``appear_distance``
        before it."""
        config.validate()
        return TrackObstacleSpec(
            shape=str(rng.choice(config.shapes)),
            radius=float(rng.uniform(*config.radius_range)),
            height=float(rng.uniform(*config.height_range)),
            colour=[float(c) for c in config.colours[rng.integers(len(config.colours))]],
            arc_length=float(arc_length),
            offset=float(rng.uniform(*config.offset_range)),
            appear_distance=float(appear_distance),
        )

    def drake_shape(self) -> tuple:
        """``(shape, pose in the obstacle's frame)``: the frame sits on the ground."""
        if self.shape == "cone":
            return Mesh(_cone_mesh(), np.array([self.radius, self.radius, self.height])), (
                RigidTransform()
            )
        centre = RigidTransform([0.0, 0.0, self.height / 2.0])
        if self.shape == "barrel":
            return Cylinder(self.radius, self.height), centre
        side = 2.0 * self.radius
        return Box(side, side, self.height), centre


def _cone_mesh() -> InMemoryMesh:
    """A unit cone (base radius 1 on ``z = 0``, apex at ``z = 1``) as an in-memory OBJ."""
    angles = 2.0 * math.pi * np.arange(CONE_SIDES) / CONE_SIDES
    lines = [f"v {math.cos(a):.6f} {math.sin(a):.6f} 0" for a in angles]
    lines += ["v 0 0 1", "v 0 0 0"]
    apex, base = CONE_SIDES + 1, CONE_SIDES + 2  # OBJ indices from 1
    slant = 1.0 / math.sqrt(2.0)
    for a in angles:
        lines.append(f"vn {slant * math.cos(a):.6f} {slant * math.sin(a):.6f} {slant:.6f}")
    lines.append("vn 0 0 -1")
    down = CONE_SIDES + 1  # the base's normal
    for i in range(CONE_SIDES):
        j = (i + 1) % CONE_SIDES
        lines.append(f"f {i + 1}//{i + 1} {j + 1}//{j + 1} {apex}//{i + 1}")
        lines.append(f"f {j + 1}//{down} {i + 1}//{down} {base}//{down}")
    return InMemoryMesh(mesh_file=MemoryFile("\n".join(lines) + "\n", ".obj", "unit_cone.obj"))


def _perception(colour: list[float]) -> PerceptionProperties:
    properties = PerceptionProperties()
    linear = [_srgb_to_linear(c) for c in colour]  # the glTF ground makes the renderer linear
    properties.AddProperty("phong", "diffuse", Rgba(*linear, 1.0))
    properties.AddProperty("label", "id", OBSTACLE_LABEL)
    return properties


class TrackObstacle(LeafSystem):
    """Poses an obstacle: parked until the car is ``appear_distance`` before it, in its place
    after, and tells where it is.

    Input port ``state`` (the car's ``[x, y, yaw, vx, vy, yaw_rate]``). Output ports
    ``geometry_pose`` (``FramePoseVector``) and ``obstacle`` (``[x, y, radius, visible]``;
    ``x``, ``y`` and ``radius`` are 0 while it is not visible). Numeric parameters
    ``[present, arc_length, offset, radius, appear_distance]`` (``present = 0``: no obstacle,
    the default). The car sees it from when its distance ahead along the track, wrapped to
    ``(-L / 2, L / 2]``, is at most ``appear_distance``: from then until it is half a lap
    behind.

    Args:
        scene_graph: The SceneGraph to register a source with.
        track: The oval (its centreline places the obstacle and measures the distance).
    """

    def __init__(self, scene_graph: SceneGraph, track: OvalTrack) -> None:
        super().__init__()
        self._track = track
        self._source_id = scene_graph.RegisterSource("track_obstacle")
        self._frame_id = scene_graph.RegisterFrame(self._source_id, GeometryFrame("obstacle"))
        radius, height = OBSTACLE_SHAPE
        self._geometry_id = scene_graph.RegisterGeometry(
            self._source_id,
            self._frame_id,
            GeometryInstance(
                RigidTransform([0.0, 0.0, height / 2]), Cylinder(radius, height), "obstacle"
            ),
        )
        scene_graph.AssignRole(self._source_id, self._geometry_id, ProximityProperties())
        scene_graph.AssignRole(
            self._source_id, self._geometry_id, MakePhongIllustrationProperties(OBSTACLE_COLOUR)
        )
        scene_graph.AssignRole(self._source_id, self._geometry_id, _perception([1.0, 0.4, 0.0]))
        self._scene_graph = scene_graph
        self._parameter_index = self.DeclareNumericParameter(
            BasicVector([0.0, 0.0, 0.0, radius, 0.0])
        )
        self._state_port = self.DeclareVectorInputPort("state", 6)
        tickets = {self._state_port.ticket(), self.all_parameters_ticket()}
        self._pose_port = self.DeclareAbstractOutputPort(
            "geometry_pose",
            lambda: AbstractValue.Make(FramePoseVector()),
            self._calc_pose,
            prerequisites_of_calc=tickets,
        )
        self._obstacle_port = self.DeclareVectorOutputPort(
            "obstacle", OBSTACLE_SIZE, self._calc_obstacle, prerequisites_of_calc=tickets
        )

    @property
    def source_id(self):
        """The SceneGraph source of the obstacle."""
        return self._source_id

    def get_state_input_port(self):
        """The car's state."""
        return self._state_port

    def get_geometry_pose_output_port(self):
        """The ``FramePoseVector`` output."""
        return self._pose_port

    def get_obstacle_output_port(self):
        """``[x, y, radius, visible]``: what an expert is told."""
        return self._obstacle_port

    def configure(self, root_context, spec: TrackObstacleSpec | None) -> None:
        """Sets the obstacle of a rollout in ``root_context`` (``spec=None``: none)."""
        parameters = self.GetMyMutableContextFromRoot(root_context).get_mutable_numeric_parameter(
            self._parameter_index
        )
        if spec is None:
            parameters.SetAtIndex(0, 0.0)
            return
        scene_graph_context = self._scene_graph.GetMyMutableContextFromRoot(root_context)
        shape, pose = spec.drake_shape()
        self._scene_graph.ChangeShape(
            scene_graph_context, self._source_id, self._geometry_id, shape, pose
        )
        replace_perception(
            self._scene_graph,
            scene_graph_context,
            self._source_id,
            self._geometry_id,
            _perception(spec.colour),
        )
        parameters.SetFromVector(
            [1.0, spec.arc_length, spec.offset, spec.radius, spec.appear_distance]
        )

    def place(self, context) -> tuple[np.ndarray, float] | None:
        """``((x, y), radius)`` of the obstacle where the car sees it at ``context``, or
        ``None`` (absent, or the car not yet within its appearing distance)."""
        present, arc_length, offset, radius, appear = context.get_numeric_parameter(
            self._parameter_index
        ).value()
        if present < 0.5:
            return None
        car = self._state_port.Eval(context)
        length = self._track.length
        ahead = (arc_length - float(self._track.arc_length(car[0], car[1]))) % length
        if ahead > length / 2.0:
            ahead -= length  # (-L / 2, L / 2]: negative once the car has passed it
        if ahead > appear:
            return None
        x, y, _ = self._track.centreline(np.array([arc_length]), offset)
        return np.array([x[0], y[0]]), float(radius)

    def _calc_pose(self, context, output) -> None:
        place = self.place(context)
        where = PARKED_POSITION if place is None else [*place[0], 0.0]
        poses = output.get_mutable_value()
        poses.clear()
        poses.set_value(self._frame_id, RigidTransform(np.asarray(where, dtype=float)))

    def _calc_obstacle(self, context, output) -> None:
        place = self.place(context)
        output.SetFromVector(np.zeros(4) if place is None else [*place[0], place[1], 1.0])

    @staticmethod
    def AddToBuilder(  # noqa: N802 (Drake naming)
        builder: DiagramBuilder, state, scene_graph: SceneGraph, track: OvalTrack
    ) -> "TrackObstacle":
        """Adds the obstacle (named ``track_obstacle``) wired to the car's ``state`` and the
        SceneGraph."""
        system = builder.AddNamedSystem("track_obstacle", TrackObstacle(scene_graph, track))
        builder.Connect(state, system.get_state_input_port())
        builder.Connect(
            system.get_geometry_pose_output_port(),
            scene_graph.get_source_pose_port(system.source_id),
        )
        return system


__all__ = [
    "OBSTACLE_SIZE",
    "TrackObstacle",
    "TrackObstacleConfig",
    "TrackObstacleSpec",
]
