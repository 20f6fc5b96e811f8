"""Drake's simple pendulum (``pydrake.examples.PendulumPlant``) as the DDP expert's model.

The plant's state is ``[theta, thetadot]`` with ``theta = 0`` hanging straight down, its input
port ``tau`` is the joint torque (N m) and its numeric parameter is ``PendulumParams``
(``mass``, ``length``, ``damping``, ``gravity``, in that order). Drake writes its dynamics as

    ``thetaddot = (tau - m g l sin theta - b thetadot) / (m l^2)``.

``PendulumModel`` implements ``systems.plants.model.DynamicsModel`` on the plant itself: the
expert's Jacobians come from Drake autodiff through the plant's ``ToAutoDiffXd()`` conversion
(``EvalTimeDerivatives`` knot by knot on the ``AutoDiffXd`` system), so the model and the
simulated plant are one and the same code. Symbolic entries go through its ``ToSymbolic()``
conversion the same way (``systems.control.symbolic_jacobians`` differentiates that expression
and compiles it). The float path is the formula above on Python floats
or numpy arrays, with the same IEEE operations as Drake's C++ (a test checks it is bit-identical
to the float plant); it serves the solver's rollouts.
"""

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from pydrake.autodiffutils import AutoDiffXd
from pydrake.examples import PendulumParams, PendulumPlant
from pydrake.symbolic import Expression, Variable

from systems.plants.model import check_named_values

STATE_NAMES = ("theta", "thetadot")
"""Names of the two state coordinates, in order."""

PARAMETER_NAMES = ("mass", "length", "damping", "gravity")
"""Names of the entries of ``PendulumParams``, in its order."""

POSITIVE_PARAMETERS = ("mass", "length", "gravity")
"""Parameters that must be strictly positive (the damping may be 0)."""


def check_pendulum_parameters(owner: str, values: Mapping[str, float]) -> None:
    """Raises ValueError for an unknown name, a non-finite value, a mass, length or gravity
    that is not > 0, or a negative damping.

    Args:
        owner: Who the parameters belong to, for the message.
        values: Name -> value.
    """
    check_named_values(owner, PARAMETER_NAMES, values, positive=POSITIVE_PARAMETERS)
    if "damping" in values and float(values["damping"]) < 0:
        raise ValueError(f"{owner} parameter damping must be >= 0, got {values['damping']!r}")


def pendulum_dynamics_floats(
    state: list[float], control: list[float], parameters: list[float]
) -> list[float]:
    """``PendulumPlant``'s time derivatives for one state on Python floats.

    Args:
        state: ``[theta, thetadot]``.
        control: ``[tau]``.
        parameters: ``[mass, length, damping, gravity]``.

    Returns:
        ``[thetadot, thetaddot]``, bit-identical to the float plant's ``EvalTimeDerivatives``.
    """
    mass, length, damping, gravity = parameters[0], parameters[1], parameters[2], parameters[3]
    theta_acc = (control[0] - mass * gravity * length * math.sin(state[0]) - damping * state[1]) / (
        mass * length * length
    )
    return [state[1], theta_acc]


def _array_dynamics(state: np.ndarray, control: np.ndarray, parameters) -> np.ndarray:
    """The same formula on float arrays ``(2, ...)`` and ``(1, ...)``."""
    mass, length, damping, gravity = (float(parameters[i]) for i in range(4))
    theta_acc = (control[0] - mass * gravity * length * np.sin(state[0]) - damping * state[1]) / (
        mass * length * length
    )
    return np.stack(np.broadcast_arrays(state[1], theta_acc))


class PendulumModel:
    """Drake's ``PendulumPlant`` as a ``DynamicsModel``: Jacobians from its ``ToAutoDiffXd()``.

    The model keeps the float plant (``plant``) and its ``AutoDiffXd`` conversion
    (``autodiff_plant``) with one context it reuses for every knot, so it is not meant to be
    called from several threads at once.

    Args:
        params: The nominal parameters (default ``PendulumParams()``: 1 kg, 0.5 m,
            0.1 kg m^2/s, 9.81 m/s^2).
    """

    num_states = 2
    num_controls = 1
    parameter_names = PARAMETER_NAMES
    angle_indices = (0,)
    compiled_dynamics = None

    def __init__(self, params: PendulumParams | None = None) -> None:
        vector = (PendulumParams() if params is None else params).CopyToVector()
        check_pendulum_parameters("pendulum model", dict(zip(PARAMETER_NAMES, vector, strict=True)))
        self._nominal = np.array(vector, dtype=float)
        self.plant = PendulumPlant()
        self.autodiff_plant = self.plant.ToAutoDiffXd()
        self._autodiff_context = self.autodiff_plant.CreateDefaultContext()
        self._autodiff_input = self.autodiff_plant.get_input_port()
        self._symbolic = None  # (plant, context, input port), converted on first symbolic call

    def default_parameters(self) -> np.ndarray:
        """``[mass, length, damping, gravity]`` of ``params``."""
        return self._nominal.copy()

    def check_parameters(self, values: Mapping[str, float]) -> None:
        """``check_pendulum_parameters`` (the damping may be 0, the others must be > 0)."""
        check_pendulum_parameters("pendulum model", values)

    @staticmethod
    def float_dynamics(state: list[float], control: list[float], parameters: list[float]):
        """``pendulum_dynamics_floats``: the solver's rollouts on Python floats."""
        return pendulum_dynamics_floats(state, control, parameters)

    def dynamics(self, state: Any, control: Any, parameters: Any) -> np.ndarray:
        """``[thetadot, thetaddot]`` for ``state`` ``(2, ...)`` and ``control`` ``(1, ...)``.

        Args:
            state: Floats, or ``AutoDiffXd`` or ``symbolic.Expression`` / ``Variable`` entries
                (an object array).
            control: The torque, of the same scalar type; its trailing axes broadcast against
                the state's.
            parameters: ``[mass, length, damping, gravity]``: floats, or entries of the same
                object scalar type (derivatives with respect to the parameters, or the
                parameters as symbols; then the result is of that type even for float states).

        Returns:
            An array ``(2, ...)`` of the inputs' scalar type: floats from the formula, or
            ``AutoDiffXd`` / ``Expression`` from that plant conversion's
            ``EvalTimeDerivatives``.

        Raises:
            TypeError: an object array of another scalar type, or one mixing ``AutoDiffXd``
                and symbolic entries.
        """
        state, control = np.asarray(state), np.asarray(control)
        floats = state.dtype != object and control.dtype != object
        if floats and np.asarray(parameters).dtype != object:
            if state.shape == (2,) and control.shape == (1,):
                values = [float(p) for p in parameters]
                return np.array(pendulum_dynamics_floats(state.tolist(), control.tolist(), values))
            return _array_dynamics(state, control, parameters)
        if _is_symbolic(state, control, parameters):
            if self._symbolic is None:
                plant = self.plant.ToSymbolic()
                self._symbolic = (plant, plant.CreateDefaultContext(), plant.get_input_port())
            return _converted_dynamics(*self._symbolic, state, control, parameters, Expression)
        autodiff = (self.autodiff_plant, self._autodiff_context, self._autodiff_input)
        return _converted_dynamics(*autodiff, state, control, parameters, AutoDiffXd)


def _is_symbolic(*arrays) -> bool:
    """Whether any entry of the (object) arrays is a ``symbolic.Expression`` or ``Variable``."""
    return any(
        isinstance(value, Expression | Variable)
        for array in arrays
        for value in np.asarray(array, dtype=object).flat
    )


def _converted_dynamics(plant, context, port, state, control, parameters, scalar) -> np.ndarray:
    """``EvalTimeDerivatives`` of a scalar conversion of the plant, one knot at a time."""
    trailing = np.broadcast_shapes(state.shape[1:], control.shape[1:])
    states = _as_scalar(np.broadcast_to(state, (2, *trailing)).reshape(2, -1), scalar)
    controls = _as_scalar(np.broadcast_to(control, (1, *trailing)).reshape(1, -1), scalar)
    context.get_mutable_numeric_parameter(0).SetFromVector(_as_scalar(parameters, scalar))
    result = np.empty(states.shape, dtype=object)
    for knot in range(states.shape[1]):
        context.SetContinuousState(states[:, knot])
        port.FixValue(context, controls[:, knot])
        result[:, knot] = plant.EvalTimeDerivatives(context).CopyToVector()
    return result.reshape(2, *trailing)


def _as_scalar(values, scalar: type) -> np.ndarray:
    """An object array of ``scalar`` (``AutoDiffXd`` or ``Expression``) of ``values``' shape
    (floats become constants, symbolic variables expressions)."""
    values = np.asarray(values, dtype=object)
    result = np.empty(values.shape, dtype=object)
    for index, value in np.ndenumerate(values):
        if isinstance(value, scalar):
            result[index] = value
        elif scalar is Expression and isinstance(value, Variable):
            result[index] = Expression(value)
        elif isinstance(value, int | float | np.floating | np.integer):
            result[index] = scalar(float(value))
        else:
            raise TypeError(
                "PendulumModel.dynamics takes float, AutoDiffXd or symbolic entries (not both "
                f"of the last two), got {type(value)} among {scalar.__name__}"
            )
    return result


__all__ = [
    "PARAMETER_NAMES",
    "POSITIVE_PARAMETERS",
    "PendulumModel",
    "STATE_NAMES",
    "check_pendulum_parameters",
    "pendulum_dynamics_floats",
]
