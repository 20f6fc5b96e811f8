"""OpenAI Gym's cart-pole as a scalar-convertible Drake system, plus its SceneGraph geometry.

The dynamics are Gym's ``CartPoleEnv`` equations (Barto, Sutton & Anderson 1983 as Gym writes
them): state ``[x, xdot, theta, thetadot]``, ``theta = 0`` upright, positive ``theta`` tips the
pole towards ``+x`` and a positive force pushes the cart towards ``+x``. Gym integrates them with
explicit Euler at ``tau = 0.02``; here they are continuous time derivatives, so a Simulator
integrates them and DDP discretises them at its own step.

``cartpole_dynamics`` is written once, generically over the scalar type and vectorised over any
trailing axes, so the same code serves the float plant, its ``AutoDiffXd`` and symbolic
conversions, and the DDP solver's batched autodiff Jacobians over a whole horizon.

The physical parameters (masses, half-length, gravity) are numeric parameters of the context, so
an experiment can change the cart mass mid-episode (the paper's disturbance) without rebuilding.
"""

import dataclasses
import math
from typing import Any

import numba
import numpy as np
from numba.extending import register_jitable
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    Box,
    Cylinder,
    FramePoseVector,
    GeometryFrame,
    GeometryInstance,
    MakePhongIllustrationProperties,
    PerceptionProperties,
    RenderLabel,
    Rgba,
    SceneGraph,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.math import max as drake_max
from pydrake.math import min as drake_min
from pydrake.systems.framework import BasicVector_, DiagramBuilder, LeafSystem, LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

from systems.plants.model import COMPILED_DYNAMICS_SIGNATURE, check_named_values
from systems.scalars import drake_scalar_arithmetic

STATE_NAMES = ("x", "xdot", "theta", "thetadot")
"""Names of the four state coordinates, in order."""

PARAMETER_NAMES = ("cart_mass", "pole_mass", "pole_half_length", "gravity")
"""Names of the entries of the plant's numeric parameter vector, in order."""


@dataclasses.dataclass
class CartPoleParams:
    """Physical constants of the cart-pole. Defaults are Gym's ``CartPoleEnv`` values.

    Attributes:
        cart_mass: Cart mass in kg (Gym ``masscart``).
        pole_mass: Pole mass in kg (Gym ``masspole``).
        pole_half_length: Half the pole's length in m (Gym ``length``).
        gravity: Gravitational acceleration in m/s^2 (Gym ``gravity``).
        force_limit: Largest force magnitude the actuator applies, in N (Gym ``force_mag``).
    """

    cart_mass: float = 1.0  # Gym masscart; the paper's nominal mass before the disturbance
    pole_mass: float = 0.1  # Gym masspole
    pole_half_length: float = 0.5  # Gym length (half the pole)
    gravity: float = 9.8  # Gym gravity
    force_limit: float = 10.0  # Gym force_mag: the actuator saturates here

    def validate(self) -> None:
        """Raises ValueError naming the first field that is not finite and positive."""
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(
                    f"CartPoleParams.{field.name} must be a finite number > 0, got {value!r}"
                )

    def as_vector(self) -> np.ndarray:
        """The numeric parameter vector ``[cart_mass, pole_mass, pole_half_length, gravity]``."""
        return np.array([getattr(self, name) for name in PARAMETER_NAMES], dtype=float)


@register_jitable  # callable from numba kernels too; Python calls are unchanged
def _accelerations(theta: Any, theta_dot: Any, force: Any, parameters: Any, sin, cos) -> tuple:
    """Gym's ``(xddot, thetaddot)``: the one formula behind every entry point below."""
    cart_mass, pole_mass, half_length, gravity = (
        parameters[0],
        parameters[1],
        parameters[2],
        parameters[3],
    )  # indexed, not unpacked: works for lists, arrays and Drake vectors alike
    sin_theta = sin(theta)
    cos_theta = cos(theta)
    total_mass = cart_mass + pole_mass
    pole_mass_length = pole_mass * half_length
    temp = (force + pole_mass_length * theta_dot * theta_dot * sin_theta) / total_mass
    theta_acc = (gravity * sin_theta - cos_theta * temp) / (
        half_length * (4.0 / 3.0 - pole_mass * cos_theta * cos_theta / total_mass)
    )
    x_acc = temp - pole_mass_length * theta_acc * cos_theta / total_mass
    return x_acc, theta_acc


def cartpole_dynamics(state: Any, force: Any, parameters: Any) -> np.ndarray:
    """Gym's cart-pole time derivatives, for any scalar type and any trailing batch axes.

    Args:
        state: Array of shape ``(4, ...)`` holding ``[x, xdot, theta, thetadot]``; entries may be
            float, ``AutoDiffXd`` or ``symbolic.Expression``.
        force: Force on the cart, shape ``(...)`` matching the trailing axes of ``state`` (or a
            scalar). It is used as given: saturation is the caller's business.
        parameters: ``[cart_mass, pole_mass, pole_half_length, gravity]``.

    Returns:
        Array of shape ``(4, ...)``: ``[xdot, xddot, thetadot, thetaddot]``.
    """
    if type(state) is np.ndarray and state.shape == (4,) and state.dtype == np.float64:
        # One float state (the plant): the same formula on Python floats, about 3x cheaper than
        # numpy's per-call overhead on 4-element arrays, and bit-identical to it.
        return np.array(
            cartpole_dynamics_floats(state.tolist(), float(force), [float(p) for p in parameters])
        )
    with drake_scalar_arithmetic(np.asarray(state)):
        x_acc, theta_acc = _accelerations(state[2], state[3], force, parameters, np.sin, np.cos)
    return np.array([state[1], x_acc, state[3], theta_acc])


def cartpole_dynamics_floats(
    state: list[float], force: float, parameters: list[float]
) -> list[float]:
    """``cartpole_dynamics`` for one state on Python floats (the DDP rollouts' fast path).

    The same formula and the same IEEE operations as the array path, so the results are
    bit-identical; ``math.sin`` raises ``ValueError`` on an infinite angle.
    """
    x_acc, theta_acc = _accelerations(state[2], state[3], force, parameters, math.sin, math.cos)
    return [state[1], x_acc, state[3], theta_acc]


@numba.njit(cache=True)
def _compiled_sin(value: float) -> float:
    return math.sin(value)


@numba.njit(cache=True)
def _compiled_cos(value: float) -> float:
    return math.cos(value)


@numba.cfunc(COMPILED_DYNAMICS_SIGNATURE, cache=True)
def cartpole_dynamics_compiled(
    state: np.ndarray, control: np.ndarray, parameters: np.ndarray, out: np.ndarray
) -> None:
    """``cartpole_dynamics`` for one state, compiled (the DDP kernels' model): a
    ``numba.cfunc`` of ``systems.plants.model.COMPILED_DYNAMICS_SIGNATURE``.

    Writes ``[xdot, xddot, thetadot, thetaddot]`` into ``out`` (shape ``(4,)``) from ``state``
    ``(4,)``, ``control`` ``(1,)`` (the force) and ``parameters`` ``(4,)``. The formula is
    ``_accelerations`` itself, with the same IEEE operations (a test checks the results are
    bit-identical to ``cartpole_dynamics_floats``).
    """
    x_acc, theta_acc = _accelerations(
        state[2], state[3], control[0], parameters, _compiled_sin, _compiled_cos
    )
    out[0] = state[1]
    out[1] = x_acc
    out[2] = state[3]
    out[3] = theta_acc


class CartPoleModel:
    """The cart-pole as the DDP expert's model (``systems.plants.model.DynamicsModel``).

    Gym's equations (``cartpole_dynamics``) for any scalar type, plus the same formula on Python
    floats and compiled (``cartpole_dynamics_compiled``) for the solver's fast rollouts.

    Args:
        params: The nominal physical parameters (default Gym's).
    """

    num_states = 4
    num_controls = 1
    parameter_names = PARAMETER_NAMES
    angle_indices = (2,)

    def __init__(self, params: CartPoleParams | None = None) -> None:
        self.params = CartPoleParams() if params is None else dataclasses.replace(params)
        self.params.validate()
        self.compiled_dynamics = cartpole_dynamics_compiled

    def default_parameters(self) -> np.ndarray:
        """``[cart_mass, pole_mass, pole_half_length, gravity]`` of ``params``."""
        return self.params.as_vector()

    def check_parameters(self, values) -> None:
        """Raises ValueError for an unknown name or a value that is not finite and > 0."""
        check_named_values("cart-pole model", PARAMETER_NAMES, values, positive=PARAMETER_NAMES)

    @staticmethod
    def dynamics(state: Any, control: Any, parameters: Any) -> np.ndarray:
        """``cartpole_dynamics`` with the control vector's first entry as the force."""
        return cartpole_dynamics(state, control[0], parameters)

    @staticmethod
    def float_dynamics(state: list[float], control: list[float], parameters: list[float]):
        """``cartpole_dynamics_floats`` with the control list's first entry as the force."""
        return cartpole_dynamics_floats(state, control[0], parameters)


def _saturate(value: Any, limit: float) -> Any:
    """Clamps ``value`` to ``[-limit, limit]`` for float, AutoDiffXd or Expression scalars; a
    non-finite float is no force (the actuator's safe state: nothing upstream should send one,
    and a NaN force would stall an error-controlled integrator)."""
    if isinstance(value, float) and not math.isfinite(value):
        return 0.0
    return drake_min(drake_max(value, -limit), limit)


@TemplateSystem.define("CartPolePlant_")
def CartPolePlant_(T):  # noqa: N802 (Drake's template naming)
    """Template over the scalar type; use ``CartPolePlant`` for ``float``."""

    class Impl(LeafSystem_[T]):
        """Gym's cart-pole: input port ``control`` (force, N), output port ``state``.

        The four physical constants are a numeric parameter of the context (see
        ``PARAMETER_NAMES``); ``set_parameters`` / ``get_parameters`` read and write them. The
        force limit is structural (set at construction): the plant saturates its input there,
        as Gym's actuator only ever applies ``+-force_mag``, and applies no force for a
        non-finite input.
        """

        def _construct(self, params: CartPoleParams | None = None, converter=None) -> None:
            LeafSystem_[T].__init__(self, converter)
            params = CartPoleParams() if params is None else dataclasses.replace(params)
            params.validate()
            self.params = params
            self._parameter_index = self.DeclareNumericParameter(
                BasicVector_[T](params.as_vector())
            )
            state_index = self.DeclareContinuousState(4)
            self._control_port = self.DeclareVectorInputPort("control", 1)
            self._state_port = self.DeclareStateOutputPort("state", state_index)

        def _construct_copy(self, other, converter=None) -> None:
            Impl._construct(self, other.params, converter=converter)

        # Ports, kept as handles (Drake convention).
        def get_control_input_port(self):
            """The force input port (size 1)."""
            return self._control_port

        def get_state_output_port(self):
            """The state output port ``[x, xdot, theta, thetadot]``."""
            return self._state_port

        @property
        def force_limit(self) -> float:
            """Largest force magnitude applied (N)."""
            return self.params.force_limit

        def get_parameters(self, context) -> np.ndarray:
            """Returns ``[cart_mass, pole_mass, pole_half_length, gravity]`` from ``context``."""
            return context.get_numeric_parameter(self._parameter_index).CopyToVector()

        def set_parameters(self, context, **values: float) -> None:
            """Sets named physical parameters in ``context`` (e.g. ``cart_mass=0.1``).

            Raises:
                ValueError: an unknown name, or a value that is not finite and positive.
            """
            check_named_values("cart-pole", PARAMETER_NAMES, values, positive=PARAMETER_NAMES)
            vector = context.get_mutable_numeric_parameter(self._parameter_index)
            for name, value in values.items():
                vector.SetAtIndex(PARAMETER_NAMES.index(name), value)

        def set_cart_mass(self, context, cart_mass: float) -> None:
            """Changes the cart mass in ``context``: the paper's disturbance."""
            self.set_parameters(context, cart_mass=cart_mass)

        def DoCalcTimeDerivatives(self, context, derivatives) -> None:  # noqa: N802
            state = context.get_continuous_state_vector().CopyToVector()
            force = _saturate(self._control_port.Eval(context)[0], self.params.force_limit)
            parameters = context.get_numeric_parameter(self._parameter_index).CopyToVector()
            derivatives.get_mutable_vector().SetFromVector(
                cartpole_dynamics(state, force, parameters)
            )

    return Impl


CartPolePlant = CartPolePlant_[None]
"""The ``float`` instantiation of ``CartPolePlant_``."""


class CartPoleGeometry(LeafSystem):
    """Registers the cart, pole and rail with a SceneGraph and poses them from the plant state.

    Follows Drake's ``PendulumGeometry`` / ``AcrobotGeometry`` pattern: input port ``state``,
    output port ``geometry_pose`` (a ``FramePoseVector``) wired to the SceneGraph's source pose
    port by ``AddToBuilder``. Geometry has illustration and perception roles, so both Meshcat and
    a camera renderer see it; each part carries its own ``RenderLabel``.
    """

    CART_LABEL = RenderLabel(1)
    POLE_LABEL = RenderLabel(2)
    RAIL_LABEL = RenderLabel(3)

    def __init__(
        self,
        scene_graph: SceneGraph,
        params: CartPoleParams | None = None,
        pole_radius: float = 0.04,
    ) -> None:
        """Registers the geometry with ``scene_graph``.

        Args:
            scene_graph: The SceneGraph to register a new source with.
            params: Only ``pole_half_length`` is used (the drawn pole's length).
            pole_radius: The drawn pole's radius (m); it has no physics. A low-resolution
                camera sees a thicker pole better.
        """
        if not (math.isfinite(pole_radius) and pole_radius > 0):
            raise ValueError(f"pole_radius must be finite and > 0, got {pole_radius!r}")
        super().__init__()
        params = CartPoleParams() if params is None else params
        self._source_id = scene_graph.RegisterSource("cartpole")
        self._cart_frame = scene_graph.RegisterFrame(self._source_id, GeometryFrame("cart"))
        self._pole_frame = scene_graph.RegisterFrame(self._source_id, GeometryFrame("pole"))
        pole_length = 2.0 * params.pole_half_length

        def add(frame, shape, pose, name, rgba, label):
            geometry_id = scene_graph.RegisterGeometry(
                self._source_id, frame, GeometryInstance(pose, shape, name)
            )
            scene_graph.AssignRole(
                self._source_id, geometry_id, MakePhongIllustrationProperties(rgba)
            )
            perception = PerceptionProperties()
            perception.AddProperty("phong", "diffuse", Rgba(*rgba))
            perception.AddProperty("label", "id", label)
            scene_graph.AssignRole(self._source_id, geometry_id, perception)

        add(
            self._cart_frame,
            Box(0.4, 0.2, 0.2),
            RigidTransform(),
            "cart",
            [0.2, 0.3, 0.8, 1.0],
            self.CART_LABEL,
        )
        add(
            self._pole_frame,
            Cylinder(pole_radius, pole_length),
            RigidTransform([0.0, 0.0, pole_length / 2.0]),
            "pole",
            [0.8, 0.3, 0.1, 1.0],
            self.POLE_LABEL,
        )
        add(
            scene_graph.world_frame_id(),
            Box(4.8, 0.04, 0.02),
            RigidTransform([0.0, 0.12, -0.11]),
            "rail",
            [0.3, 0.3, 0.3, 1.0],
            self.RAIL_LABEL,
        )
        self._state_port = self.DeclareVectorInputPort("state", 4)
        self._pose_port = self.DeclareAbstractOutputPort(
            "geometry_pose", lambda: AbstractValue.Make(FramePoseVector()), self._calc_poses
        )

    def get_state_input_port(self):
        """The plant-state input port."""
        return self._state_port

    def get_geometry_pose_output_port(self):
        """The ``FramePoseVector`` output port."""
        return self._pose_port

    def _calc_poses(self, context, output) -> None:
        x, _, theta, _ = self._state_port.Eval(context)
        if not (math.isfinite(x) and math.isfinite(theta)):  # SceneGraph refuses such poses
            x, theta = 0.0, 0.0  # drawn upright at the centre; cameras mark the frame (ImageStack)
        poses = output.get_mutable_value()
        poses.clear()
        poses.set_value(self._cart_frame, RigidTransform([x, 0.0, 0.0]))
        # Positive theta tips the pole towards +x: a rotation about world +y.
        poses.set_value(
            self._pole_frame, RigidTransform(RotationMatrix.MakeYRotation(theta), [x, 0.0, 0.1])
        )

    @staticmethod
    def AddToBuilder(  # noqa: N802 (Drake naming)
        builder: DiagramBuilder,
        cartpole_state_port,
        scene_graph: SceneGraph,
        params: CartPoleParams | None = None,
        pole_radius: float = 0.04,
    ) -> "CartPoleGeometry":
        """Adds the geometry system and connects it to the plant state and the SceneGraph."""
        geometry = builder.AddNamedSystem(
            "cartpole_geometry", CartPoleGeometry(scene_graph, params, pole_radius)
        )
        builder.Connect(cartpole_state_port, geometry.get_state_input_port())
        builder.Connect(
            geometry.get_geometry_pose_output_port(),
            scene_graph.get_source_pose_port(geometry._source_id),
        )
        return geometry


__all__ = [
    "CartPoleGeometry",
    "CartPoleParams",
    "CartPolePlant",
    "CartPolePlant_",
    "PARAMETER_NAMES",
    "STATE_NAMES",
    "cartpole_dynamics",
    "cartpole_dynamics_compiled",
    "cartpole_dynamics_floats",
]
