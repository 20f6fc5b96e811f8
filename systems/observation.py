"""The learner's view of a state: angles as ``(sin, cos)``, every other coordinate as it is.

``angle_features`` maps state rows to features, ``StateFeatureObservation`` is the LeafSystem
that does it in a diagram (input ``state``, output ``observation``). A state observation for
any plant: the cart-pole's ``[x, xdot, theta, thetadot]`` becomes
``[x, xdot, sin theta, cos theta, thetadot]``.
"""

from collections.abc import Sequence

import numpy as np
from pydrake.systems.framework import LeafSystem


def wrap_angle(theta: np.ndarray | float) -> np.ndarray | float:
    """Wraps an angle to ``[-pi, pi)``: a pole that swung over the top is upright again."""
    return (np.asarray(theta) + np.pi) % (2.0 * np.pi) - np.pi


def angle_features(states: np.ndarray, angle_indices: Sequence[int]) -> np.ndarray:
    """State rows ``(..., n)`` to features ``(..., n + len(angle_indices))``: each angle is
    replaced, in place, by its sine and cosine."""
    states = np.asarray(states, dtype=float)
    columns = []
    for index in range(states.shape[-1]):
        if index in angle_indices:
            columns += [np.sin(states[..., index]), np.cos(states[..., index])]
        else:
            columns.append(states[..., index])
    return np.stack(columns, axis=-1)


class StateFeatureObservation(LeafSystem):
    """Input ``state`` (n) -> output ``observation`` (``angle_features`` of it).

    Args:
        num_states: ``n``.
        angle_indices: Which state coordinates are angles.
    """

    def __init__(self, num_states: int, angle_indices: Sequence[int]) -> None:
        super().__init__()
        self.angle_indices = tuple(int(i) for i in angle_indices)
        if any(not 0 <= i < num_states for i in self.angle_indices):
            raise ValueError(
                f"angle_indices must lie in [0, {num_states}), got {self.angle_indices}"
            )
        self._state_port = self.DeclareVectorInputPort("state", num_states)
        self.DeclareVectorOutputPort(
            "observation",
            num_states + len(self.angle_indices),
            lambda context, output: output.SetFromVector(
                angle_features(self._state_port.Eval(context), self.angle_indices)
            ),
        )
