"""A 1/5-scale rally car as a planar dynamic bicycle: a scalar-convertible Drake system.

State ``[x, y, yaw, vx, vy, yaw_rate]``: the body origin (at the centre of mass) in the world,
the yaw, and the body-frame velocities and yaw rate. Inputs ``[steering, throttle]`` in
``[-1, 1]``: the plant saturates both, the steering command scales the front wheels' angle
``delta = steering * steering_limit`` and the throttle the rear axle's drive force
``throttle * max_drive_force`` (negative: braking). The equations, in the body frame:

    vx' = (F_x - F_yf sin delta - drag) / m + vy r
    vy' = (F_yr + F_yf cos delta) / m - vx r
    r'  = (l_f F_yf cos delta - l_r F_yr) / I_z

with the pose from the kinematics ``x' = vx cos yaw - vy sin yaw``, ``y' = vx sin yaw +
vy cos yaw``, ``yaw' = r``, and ``drag = c_roll m g tanh(vx / 0.1) + c_aero vx |vx|``.

Tyres (lateral forces only; the drive force acts along the rear wheel): Pacejka's magic
formula with the load of a static axle, ``F_y = -mu F_z sin(C atan(B alpha))``, with the slip
angles ``alpha_f = atan((vy + l_f r) / v) - delta`` and ``alpha_r = atan((vy - l_r r) / v)``,
``v = sqrt(vx^2 + v_0^2)`` (``v_0`` keeps the slip angles defined at a standstill; at the
5 m/s of the task it changes them by under 1 %). ``C = 1.4`` is the usual lateral shape factor
(Pacejka, *Tire and Vehicle Dynamics*, 3rd ed., 2012, ch. 4: 1.3-1.6 for lateral force);
``B = 12`` at the rear puts the force's peak at a slip angle of about 10 degrees, a soft
off-road tyre's; ``B = 7.5`` at the front makes the car understeer as AutoRally's does
(steering 0.2 at 5 m/s turns on a 9-10 m radius; with equal factors and load-proportional
forces a bicycle is exactly neutral, 7.8 m); ``mu = 0.7`` is dirt's friction. Mass, axle
distances and steering limit are the AutoRally platform's published ones (Goldfain et al.,
"AutoRally", IEEE Control Systems 2019); its models' yaw inertia is a placeholder, so
``1.5 kg m^2`` is a box estimate of its 0.9 x 0.25 m body. The drive force (60 N, about 0.28 g)
and the drag coefficients are this project's round numbers for a 1/5-scale electric car.

``bicycle_dynamics`` is written once, generically over the scalar type and vectorised over
trailing axes, so the float plant, its ``AutoDiffXd`` and symbolic conversions and an expert's
batched Jacobians share it. The physical parameters (``PARAMETER_NAMES``) are a numeric
parameter of the context: a disturbance changes the friction or the mass mid-episode.
"""

import dataclasses
import math
from typing import Any

import numba
import numpy as np
from pydrake.math import max as drake_max
from pydrake.math import min as drake_min
from pydrake.systems.framework import BasicVector_, LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

from systems.plants.model import COMPILED_DYNAMICS_SIGNATURE, check_named_values

STATE_NAMES = ("x", "y", "yaw", "vx", "vy", "yaw_rate")
"""Names of the six state coordinates, in order."""

CONTROL_NAMES = ("steering", "throttle")
"""Names of the two inputs, in order (each in ``[-1, 1]``)."""

PARAMETER_NAMES = (
    "mass",
    "yaw_inertia",
    "front_axle_distance",
    "rear_axle_distance",
    "friction",
    "front_stiffness_factor",
    "rear_stiffness_factor",
    "tyre_shape_factor",
    "steering_limit",
    "max_drive_force",
    "rolling_resistance",
    "aero_drag",
    "gravity",
)
"""Names of the entries of the plant's numeric parameter vector, in order."""

POSITIVE_PARAMETERS = PARAMETER_NAMES[:10] + ("gravity",)
"""Parameters that must be > 0 (the drag coefficients may be 0)."""

STANDSTILL_SPEED = 0.5
"""``v_0`` (m/s) of the slip angles' ``sqrt(vx^2 + v_0^2)``."""


@dataclasses.dataclass
class BicycleParams:
    """Physical constants of the rally car (see the module docstring for their sources).

    Attributes:
        mass: Total mass (kg).
        yaw_inertia: Yaw moment of inertia about the centre of mass (kg m^2).
        front_axle_distance: Centre of mass to the front axle, ``l_f`` (m).
        rear_axle_distance: Centre of mass to the rear axle, ``l_r`` (m).
        friction: Tyre-road friction coefficient ``mu``.
        front_stiffness_factor: Pacejka's ``B`` of the front tyres (1/rad).
        rear_stiffness_factor: Pacejka's ``B`` of the rear tyres (1/rad).
        tyre_shape_factor: Pacejka's ``C``.
        steering_limit: The front wheels' angle at a full steering command (rad).
        max_drive_force: The rear axle's force at full throttle (N).
        rolling_resistance: Rolling-resistance coefficient (force per unit weight).
        aero_drag: Aerodynamic drag coefficient (N s^2 / m^2).
        gravity: Gravitational acceleration (m/s^2).
    """

    mass: float = 21.9  # chassis 20.5 kg + four wheels
    yaw_inertia: float = 1.5  # box estimate of a 0.9 x 0.25 m body
    front_axle_distance: float = 0.34
    rear_axle_distance: float = 0.23
    friction: float = 0.7  # dirt
    front_stiffness_factor: float = 7.5  # understeer: 9-10 m turns at 0.2 steering, 5 m/s
    rear_stiffness_factor: float = 12.0  # force peak near 10 degrees of slip
    tyre_shape_factor: float = 1.4  # Pacejka's lateral shape factor range 1.3-1.6
    steering_limit: float = 0.3665  # 21 degrees at the wheels
    max_drive_force: float = 60.0  # about 0.28 g of acceleration
    rolling_resistance: float = 0.02  # dirt under small pneumatic tyres
    aero_drag: float = 0.1  # 2.5 N at 5 m/s
    gravity: float = 9.81

    def validate(self) -> None:
        """Raises ValueError naming the first field that is out of range."""
        check_named_values(
            "BicycleParams", PARAMETER_NAMES, self.as_dict(), positive=POSITIVE_PARAMETERS
        )
        for name in ("rolling_resistance", "aero_drag"):
            if getattr(self, name) < 0:
                raise ValueError(f"BicycleParams.{name} must be >= 0, got {getattr(self, name)}")

    def as_dict(self) -> dict[str, float]:
        """Name -> value, in ``PARAMETER_NAMES`` order."""
        return {name: getattr(self, name) for name in PARAMETER_NAMES}

    def as_vector(self) -> np.ndarray:
        """The numeric parameter vector, in ``PARAMETER_NAMES`` order."""
        return np.array([getattr(self, name) for name in PARAMETER_NAMES], dtype=float)


def check_bicycle_parameters(owner: str, values) -> None:
    """Raises ValueError for an unknown name, a non-finite value, a value of a positive
    parameter that is not > 0, or a negative drag coefficient."""
    check_named_values(owner, PARAMETER_NAMES, values, positive=POSITIVE_PARAMETERS)
    for name in ("rolling_resistance", "aero_drag"):
        if name in values and float(values[name]) < 0:
            raise ValueError(f"{owner} parameter {name} must be >= 0, got {values[name]!r}")


def _clip(value: Any, limit: float) -> Any:
    """``value`` clamped to ``[-limit, limit]`` for any scalar type (elementwise); a
    non-finite float entry is 0 (no steering, no drive: the actuator's safe state)."""
    array = np.asarray(value)
    if array.dtype != object:
        return np.clip(np.where(np.isfinite(array), array, 0.0), -limit, limit)
    return np.vectorize(lambda v: drake_min(drake_max(v, -limit), limit), otypes=[object])(array)


def body_accelerations(velocity: Any, control: Any, parameters: Any) -> np.ndarray:
    """``d/dt (vx, vy, yaw_rate)`` of the dynamic bicycle (the part a learned model replaces).

    Args:
        velocity: ``(3, ...)``: ``[vx, vy, yaw_rate]``; float, ``AutoDiffXd`` or symbolic.
        control: ``(2, ...)``: ``[steering, throttle]``, used as given (the plant saturates
            before calling this).
        parameters: The ``PARAMETER_NAMES`` vector.

    Returns:
        ``(3, ...)`` accelerations.
    """
    # numpy scalars as Python floats: an np.float64 times a symbolic entry warns in numpy
    values = [float(v) if isinstance(v, np.floating) else v for v in parameters]
    (mass, inertia, l_front, l_rear, mu, b_front, b_rear, shape) = values[:8]
    steer_limit, drive, roll, aero, g = values[8:13]
    vx, vy, yaw_rate = velocity[0], velocity[1], velocity[2]
    delta = control[0] * steer_limit
    speed = np.sqrt(vx * vx + STANDSTILL_SPEED * STANDSTILL_SPEED)
    alpha_front = np.arctan((vy + l_front * yaw_rate) / speed) - delta
    alpha_rear = np.arctan((vy - l_rear * yaw_rate) / speed)
    wheelbase = l_front + l_rear
    load_front = mass * g * l_rear / wheelbase
    load_rear = mass * g * l_front / wheelbase
    force_front = -mu * load_front * np.sin(shape * np.arctan(b_front * alpha_front))
    force_rear = -mu * load_rear * np.sin(shape * np.arctan(b_rear * alpha_rear))
    drag = roll * mass * g * np.tanh(vx / 0.1) + aero * vx * np.sqrt(vx * vx + 1e-6)
    cos_delta, sin_delta = np.cos(delta), np.sin(delta)
    vx_dot = (control[1] * drive - force_front * sin_delta - drag) / mass + vy * yaw_rate
    vy_dot = (force_rear + force_front * cos_delta) / mass - vx * yaw_rate
    yaw_acc = (l_front * force_front * cos_delta - l_rear * force_rear) / inertia
    return np.array([vx_dot, vy_dot, yaw_acc])


def pose_rates(state: Any) -> np.ndarray:
    """``d/dt (x, y, yaw)`` from the body-frame velocities (the kinematics, exact)."""
    yaw, vx, vy = state[2], state[3], state[4]
    cos_yaw, sin_yaw = np.cos(yaw), np.sin(yaw)
    return np.array([vx * cos_yaw - vy * sin_yaw, vx * sin_yaw + vy * cos_yaw, state[5]])


def bicycle_dynamics(state: Any, control: Any, parameters: Any) -> np.ndarray:
    """The dynamic bicycle's time derivatives ``(6, ...)`` for ``state`` ``(6, ...)`` and
    ``control`` ``(2, ...)``, for any scalar type (see ``body_accelerations``)."""
    state = np.asarray(state)
    return np.concatenate(
        [pose_rates(state), body_accelerations(state[3:6], np.asarray(control), parameters)]
    )


@numba.cfunc(COMPILED_DYNAMICS_SIGNATURE, cache=True)
def bicycle_dynamics_compiled(
    state: np.ndarray, control: np.ndarray, parameters: np.ndarray, out: np.ndarray
) -> None:
    """``bicycle_dynamics`` for one state, compiled (the expert's rollouts): a ``numba.cfunc``
    of ``systems.plants.model.COMPILED_DYNAMICS_SIGNATURE`` writing ``xdot`` into ``out``
    (a test checks it against the generic formula to 1e-12)."""
    mass, inertia, l_front, l_rear = parameters[0], parameters[1], parameters[2], parameters[3]
    mu, b_front, b_rear, shape = parameters[4], parameters[5], parameters[6], parameters[7]
    steer_limit, drive, roll, aero, g = (
        parameters[8],
        parameters[9],
        parameters[10],
        parameters[11],
        parameters[12],
    )
    yaw, vx, vy, yaw_rate = state[2], state[3], state[4], state[5]
    delta = control[0] * steer_limit
    speed = math.sqrt(vx * vx + STANDSTILL_SPEED * STANDSTILL_SPEED)
    alpha_front = math.atan((vy + l_front * yaw_rate) / speed) - delta
    alpha_rear = math.atan((vy - l_rear * yaw_rate) / speed)
    wheelbase = l_front + l_rear
    force_front = (
        -mu * (mass * g * l_rear / wheelbase) * math.sin(shape * math.atan(b_front * alpha_front))
    )
    force_rear = (
        -mu * (mass * g * l_front / wheelbase) * math.sin(shape * math.atan(b_rear * alpha_rear))
    )
    drag = roll * mass * g * math.tanh(vx / 0.1) + aero * vx * math.sqrt(vx * vx + 1e-6)
    cos_delta, sin_delta = math.cos(delta), math.sin(delta)
    cos_yaw, sin_yaw = math.cos(yaw), math.sin(yaw)
    out[0] = vx * cos_yaw - vy * sin_yaw
    out[1] = vx * sin_yaw + vy * cos_yaw
    out[2] = yaw_rate
    out[3] = (control[1] * drive - force_front * sin_delta - drag) / mass + vy * yaw_rate
    out[4] = (force_rear + force_front * cos_delta) / mass - vx * yaw_rate
    out[5] = (l_front * force_front * cos_delta - l_rear * force_rear) / inertia


class BicycleModel:
    """The dynamic bicycle as the expert's model (``systems.plants.model.DynamicsModel``): the
    true model, beside which the learned one (``systems.plants.ssgp_bicycle``) is measured.

    Args:
        params: The nominal physical parameters (default ``BicycleParams()``); a model with
            mis-set tyre constants is this class with other ``params``.
    """

    num_states = 6
    num_controls = 2
    parameter_names = PARAMETER_NAMES
    angle_indices = (2,)

    def __init__(self, params: BicycleParams | None = None) -> None:
        self.params = BicycleParams() if params is None else dataclasses.replace(params)
        self.params.validate()
        self.compiled_dynamics = bicycle_dynamics_compiled

    def default_parameters(self) -> np.ndarray:
        """The ``PARAMETER_NAMES`` vector of ``params``."""
        return self.params.as_vector()

    def check_parameters(self, values) -> None:
        """``check_bicycle_parameters``."""
        check_bicycle_parameters("bicycle model", values)

    @staticmethod
    def dynamics(state: Any, control: Any, parameters: Any) -> np.ndarray:
        """``bicycle_dynamics`` (the expert's box keeps the controls within ``[-1, 1]``)."""
        return bicycle_dynamics(state, control, parameters)

    @staticmethod
    def float_dynamics(state: list, control: list, parameters: list) -> list:
        """``bicycle_dynamics`` on one state, as floats (the compiled formula)."""
        out = np.empty(6)
        bicycle_dynamics_compiled(
            np.array(state, dtype=float),
            np.array(control, dtype=float),
            np.array(parameters, dtype=float),
            out,
        )
        return out.tolist()


@TemplateSystem.define("BicyclePlant_")
def BicyclePlant_(T):  # noqa: N802 (Drake's template naming)
    """Template over the scalar type; use ``BicyclePlant`` for ``float``."""

    class Impl(LeafSystem_[T]):
        """The rally car: input port ``control`` (``[steering, throttle]``, each saturated at
        1), output port ``state`` (``STATE_NAMES``). The physical constants are a numeric
        parameter of the context (``set_parameters`` / ``get_parameters``)."""

        def _construct(self, params: BicycleParams | None = None, converter=None) -> None:
            LeafSystem_[T].__init__(self, converter)
            params = BicycleParams() if params is None else dataclasses.replace(params)
            params.validate()
            self.params = params
            self._parameter_index = self.DeclareNumericParameter(
                BasicVector_[T](params.as_vector())
            )
            state_index = self.DeclareContinuousState(6)
            self._control_port = self.DeclareVectorInputPort("control", 2)
            self._state_port = self.DeclareStateOutputPort("state", state_index)

        def _construct_copy(self, other, converter=None) -> None:
            Impl._construct(self, other.params, converter=converter)

        def get_control_input_port(self):
            """The ``[steering, throttle]`` input port (size 2)."""
            return self._control_port

        def get_state_output_port(self):
            """The state output port ``[x, y, yaw, vx, vy, yaw_rate]``."""
            return self._state_port

        def get_parameters(self, context) -> np.ndarray:
            """The ``PARAMETER_NAMES`` vector in ``context``."""
            return context.get_numeric_parameter(self._parameter_index).CopyToVector()

        def set_parameters(self, context, **values: float) -> None:
            """Sets named physical parameters in ``context`` (e.g. ``friction=0.4``).

            Raises:
                ValueError: an unknown name or a value out of range.
            """
            check_bicycle_parameters("bicycle", values)
            vector = context.get_mutable_numeric_parameter(self._parameter_index)
            for name, value in values.items():
                vector.SetAtIndex(PARAMETER_NAMES.index(name), value)

        def DoCalcTimeDerivatives(self, context, derivatives) -> None:  # noqa: N802
            state = context.get_continuous_state_vector().CopyToVector()
            control = _clip(self._control_port.Eval(context), 1.0)
            parameters = context.get_numeric_parameter(self._parameter_index).CopyToVector()
            derivatives.get_mutable_vector().SetFromVector(
                bicycle_dynamics(state, control, parameters)
            )

    return Impl


BicyclePlant = BicyclePlant_[None]
"""The ``float`` instantiation of ``BicyclePlant_``."""


def kinematic_turn_radius(params: BicycleParams, steering: float) -> float:
    """The no-slip turn radius (m) at a steering command: ``L / tan(delta)`` (a reference
    for tests and figures; the dynamic car turns wider as its tyres slip)."""
    delta = steering * params.steering_limit
    return (params.front_axle_distance + params.rear_axle_distance) / math.tan(abs(delta))


__all__ = [
    "BicycleModel",
    "BicycleParams",
    "BicyclePlant",
    "BicyclePlant_",
    "CONTROL_NAMES",
    "PARAMETER_NAMES",
    "STATE_NAMES",
    "bicycle_dynamics",
    "bicycle_dynamics_compiled",
    "body_accelerations",
    "check_bicycle_parameters",
    "kinematic_turn_radius",
    "pose_rates",
]
