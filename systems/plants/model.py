"""What a plant's model offers the MPC expert: the ``DynamicsModel`` protocol.

The expert (``systems.control.mpc.DdpMpcController``) is written against this protocol only, so
a new plant brings its own model object and nothing in ``systems/control`` changes. A model
knows its sizes, the names and default values of its physical parameters (the expert keeps them
in its context, so a disturbance can change them mid-episode), which state coordinates are
angles (the cost treats them as ``1 - cos``), and its continuous dynamics written generically over
the scalar type, so the expert discretises them at its period and takes their Jacobians with
Drake autodiff.

``COMPILED_DYNAMICS_SIGNATURE`` is the one type a model's optional compiled dynamics must have:
``(x (n,), u (m,), parameters (p,), out (n,)) -> None``, all contiguous float64 arrays. The
solver's numba kernels (``systems.control.ddp_compiled``) take any ``numba.cfunc`` of it.

``LinearInParameters`` is what a model whose dynamics are linear in a set of base parameters
offers online identification (the cart-pole's regressor, ``systems.plants.cartpole_regressor``).
"""

from collections.abc import Callable, Mapping, Sequence
from typing import Protocol, runtime_checkable

import numba
import numpy as np

_VECTOR = numba.float64[::1]
COMPILED_DYNAMICS_SIGNATURE = numba.void(_VECTOR, _VECTOR, _VECTOR, _VECTOR)
"""``(x (n,), u (m,), parameters (p,), out (n,)) -> None``, all contiguous float64 arrays."""


@runtime_checkable
class DynamicsModel(Protocol):
    """A continuous-time plant model the DDP expert can plan with.

    Attributes:
        num_states: ``n``.
        num_controls: ``m``.
        parameter_names: Names of the physical parameters, in the order of the vectors below.
        angle_indices: State coordinates that are angles (periodic in the cost).
    """

    num_states: int
    num_controls: int
    parameter_names: tuple[str, ...]
    angle_indices: tuple[int, ...]

    def default_parameters(self) -> np.ndarray:
        """The nominal parameter vector (float64, ``len(parameter_names)``)."""
        ...

    def check_parameters(self, values: Mapping[str, float]) -> None:
        """Raises ValueError naming the first unknown name or out-of-range value."""
        ...

    def dynamics(self, state: np.ndarray, control: np.ndarray, parameters) -> np.ndarray:
        """``xdot = f(x, u)`` for ``state`` ``(n, ...)`` and ``control`` ``(m, ...)``.

        Generic over the scalar type: float arrays and ``AutoDiffXd`` object arrays (the
        expert's Jacobians come from Drake autodiff through this function), vectorised over the
        trailing axes.
        """
        ...

    # Optional fast paths (``None`` where a model has none):
    # float_dynamics(x: list[n], u: list[m], parameters: list[p]) -> n floats, bit-identical to
    # ``dynamics`` on one state; compiled_dynamics: a ``numba.cfunc`` of
    # ``COMPILED_DYNAMICS_SIGNATURE``. A model may also offer ``jacobian_kernel(states,
    # controls, parameters, time_step, a_out, b_out)`` (the Euler Jacobians, equal to autodiff
    # through ``dynamics``): the expert then uses it instead of compiling the symbolic ones.
    float_dynamics: Callable[[list, list, list], Sequence[float]] | None
    compiled_dynamics: Callable[..., None] | None


@runtime_checkable
class LinearInParameters(Protocol):
    """A model whose dynamics are linear in a set of base parameters: what online
    identification (``systems.learning.identification``) needs of it.

    One step of the plant gives ``rows`` equations ``Phi b = y`` in the base parameters ``b``
    (for a mechanical plant, the manipulator equation ``M(q) qdd + c(q, qd) + g(q) = B u``
    rearranged into its standard regressor); ``physical_parameters`` maps ``b`` back to the
    model's named parameters (``DynamicsModel.parameter_names``).

    Attributes:
        parameter_names: The physical parameters, in the expert model's order.
        base_names: The base parameters, in the order of ``b``.
        row_names: The regressor's equations (e.g. ``"cart force"``), for messages and docs.
    """

    parameter_names: tuple[str, ...]
    base_names: tuple[str, ...]
    row_names: tuple[str, ...]

    def regressor(
        self, state: np.ndarray, derivative: np.ndarray, control: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(Phi (rows, len(base_names)), y (rows,))`` at ``state`` with the measured state
        derivative ``derivative`` under ``control`` (the applied, saturated one)."""
        ...

    def base_parameters(self, parameters: np.ndarray) -> np.ndarray:
        """``b`` of a physical parameter vector."""
        ...

    def physical_parameters(self, base: np.ndarray) -> np.ndarray:
        """The physical parameter vector of ``b`` (``b`` must come from a physical plant)."""
        ...


def check_named_values(
    owner: str, names: Sequence[str], values: Mapping[str, float], positive: Sequence[str] = ()
) -> None:
    """Raises ValueError unless every key is in ``names`` and every value is finite
    (and ``> 0`` for the names in ``positive``).

    Args:
        owner: Who the parameters belong to, for the message (e.g. ``"cart-pole"``).
        names: The allowed names.
        values: Name -> value.
        positive: Names whose values must be strictly positive.
    """
    for name, value in values.items():
        if name not in names:
            raise ValueError(f"unknown {owner} parameter {name!r}; expected one of {tuple(names)}")
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{owner} parameter {name} must be a number, got {value!r}") from None
        if not np.isfinite(number) or (name in positive and number <= 0):
            bound = "finite and > 0" if name in positive else "finite"
            raise ValueError(f"{owner} parameter {name} must be {bound}, got {value!r}")
