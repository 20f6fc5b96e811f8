"""The vision disturbance: a never-seen object that appears in the camera's view at ``t'``.

``NovelObject`` registers one geometry on its own SceneGraph frame with a *perception* role only
(no illustration, no proximity: it is seen by cameras, never touched) and its own
``RenderLabel``, so a label image tells exactly which pixels it covers. Until ``appear_time`` the
frame is parked far below the scene, outside every view; from then on it stands at ``position``.
Shape, size and grey level are set per rollout in the context (``SceneGraph.ChangeShape`` and a
replaced perception role), and the appearance time and position are numeric parameters, so a
CEM rollout draws a new object without rebuilding the diagram.
"""

import dataclasses
import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    Box,
    Cylinder,
    FramePoseVector,
    GeometryFrame,
    GeometryInstance,
    PerceptionProperties,
    RenderLabel,
    Rgba,
    SceneGraph,
    Sphere,
)
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem

from systems.perception.roles import replace_perception

NOVEL_OBJECT_LABEL = RenderLabel(10)
"""The object's render label (the cart-pole's parts use 1-3)."""

PARKED_POSITION = np.array([0.0, 0.0, -100.0])
"""Where the object waits before it appears: far below every camera's view."""

SHAPES = ("box", "sphere", "cylinder")


@dataclasses.dataclass
class NovelObjectConfig:
    """The distribution novel objects are drawn from.

    Attributes:
        shapes: Shapes to choose from (``box``, ``sphere``, ``cylinder``).
        size_range: Characteristic size (m): box edge, sphere diameter, cylinder height.
        grey_range: Grey level in [0, 1].
        x_range: Horizontal position along the rail (m).
        y_range: Depth (m); the camera looks along +y from ``y = -distance``.
        z_range: Height of the object's centre (m).
    """

    shapes: list[str] = dataclasses.field(default_factory=lambda: list(SHAPES))
    size_range: list[float] = dataclasses.field(default_factory=lambda: [0.15, 0.6])
    grey_range: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.6])
    x_range: list[float] = dataclasses.field(default_factory=lambda: [-1.5, 1.5])
    y_range: list[float] = dataclasses.field(default_factory=lambda: [-1.0, 0.5])
    z_range: list[float] = dataclasses.field(default_factory=lambda: [0.1, 1.0])

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        if not self.shapes or any(shape not in SHAPES for shape in self.shapes):
            raise ValueError(f"NovelObjectConfig.shapes must be a non-empty subset of {SHAPES}")
        for name in ("size_range", "grey_range", "x_range", "y_range", "z_range"):
            low, high = getattr(self, name)
            if not (math.isfinite(low) and math.isfinite(high) and low <= high):
                raise ValueError(f"NovelObjectConfig.{name} must be [low, high] with low <= high")
        if self.size_range[0] <= 0 or not 0 <= self.grey_range[0] <= self.grey_range[1] <= 1:
            raise ValueError("NovelObjectConfig.size_range must be > 0, grey_range in [0, 1]")


@dataclasses.dataclass
class NovelObjectSpec:
    """One drawn object."""

    shape: str
    size: float
    grey: float
    position: np.ndarray

    @staticmethod
    def draw(config: NovelObjectConfig, rng: np.random.Generator) -> "NovelObjectSpec":
        """A random object from ``config``."""
        config.validate()
        return NovelObjectSpec(
            shape=str(rng.choice(config.shapes)),
            size=float(rng.uniform(*config.size_range)),
            grey=float(rng.uniform(*config.grey_range)),
            position=np.array(
                [
                    rng.uniform(*config.x_range),
                    rng.uniform(*config.y_range),
                    rng.uniform(*config.z_range),
                ]
            ),
        )

    def drake_shape(self):
        """The SceneGraph shape of this object."""
        if self.shape == "box":
            return Box(self.size, self.size, self.size)
        if self.shape == "sphere":
            return Sphere(self.size / 2.0)
        return Cylinder(self.size / 3.0, self.size)


def _perception(grey: float) -> PerceptionProperties:
    properties = PerceptionProperties()
    properties.AddProperty("phong", "diffuse", Rgba(grey, grey, grey, 1.0))
    properties.AddProperty("label", "id", NOVEL_OBJECT_LABEL)
    return properties


class NovelObject(LeafSystem):
    """Poses the novel object: parked before ``appear_time``, at ``position`` after.

    Output port ``geometry_pose`` (``FramePoseVector``). Numeric parameters:
    ``[appear_time, x, y, z]`` (``appear_time = inf``: never appears).
    """

    def __init__(self, scene_graph: SceneGraph) -> None:
        super().__init__()
        self._source_id = scene_graph.RegisterSource("novel_object")
        self._frame_id = scene_graph.RegisterFrame(self._source_id, GeometryFrame("novel_object"))
        self._geometry_id = scene_graph.RegisterGeometry(
            self._source_id,
            self._frame_id,
            GeometryInstance(RigidTransform(), Box(0.3, 0.3, 0.3), "novel_object"),
        )
        scene_graph.AssignRole(self._source_id, self._geometry_id, _perception(0.2))
        self._scene_graph = scene_graph
        self._parameter_index = self.DeclareNumericParameter(
            BasicVector([math.inf, *PARKED_POSITION])
        )
        self._pose_port = self.DeclareAbstractOutputPort(
            "geometry_pose",
            lambda: AbstractValue.Make(FramePoseVector()),
            self._calc_pose,
            prerequisites_of_calc={self.time_ticket(), self.all_parameters_ticket()},
        )

    def get_geometry_pose_output_port(self):
        """The ``FramePoseVector`` output."""
        return self._pose_port

    def configure(self, root_context, spec: NovelObjectSpec | None, appear_time: float) -> None:
        """Sets the object of a rollout in ``root_context`` (``spec=None``: no object)."""
        scene_graph_context = self._scene_graph.GetMyMutableContextFromRoot(root_context)
        parameters = self.GetMyMutableContextFromRoot(root_context).get_mutable_numeric_parameter(
            self._parameter_index
        )
        if spec is None:
            parameters.SetFromVector([math.inf, *PARKED_POSITION])
            return
        self._scene_graph.ChangeShape(
            scene_graph_context, self._source_id, self._geometry_id, spec.drake_shape()
        )
        replace_perception(
            self._scene_graph,
            scene_graph_context,
            self._source_id,
            self._geometry_id,
            _perception(spec.grey),
        )
        parameters.SetFromVector([appear_time, *spec.position])

    def _calc_pose(self, context, output) -> None:
        appear_time, *position = context.get_numeric_parameter(self._parameter_index).value()
        where = position if context.get_time() >= appear_time else PARKED_POSITION
        poses = output.get_mutable_value()
        poses.clear()
        poses.set_value(self._frame_id, RigidTransform(np.asarray(where, dtype=float)))

    @staticmethod
    def AddToBuilder(builder: DiagramBuilder, scene_graph: SceneGraph) -> "NovelObject":  # noqa: N802
        """Adds the object (named ``novel_object``) and connects it to the SceneGraph."""
        system = builder.AddNamedSystem("novel_object", NovelObject(scene_graph))
        builder.Connect(
            system.get_geometry_pose_output_port(),
            scene_graph.get_source_pose_port(system._source_id),
        )
        return system
