"""The rally car's learned model for the expert: exact kinematics plus SSGP accelerations.

``SsgpBicycleModel`` implements ``systems.plants.model.DynamicsModel`` for the bicycle's state
``[x, y, yaw, vx, vy, yaw_rate]`` and inputs ``[steering, throttle]``: the pose rates are the
kinematics (``systems.plants.bicycle.pose_rates``, exact), and ``d/dt (vx, vy, yaw_rate)`` are
the means of three sparse spectrum GPs (``systems.learning.ssgp``) of the inputs
``z = [vx, vy, yaw_rate, steering, throttle]`` (Pan & Theodorou 2017). The three GPs are fitted
on the same inputs, so they share the input scaling; each has its own frequencies and
hyperparameters.

For the expert the three are stacked into one feature map (``refresh`` after every fit or
update): the solver's rollouts take one matrix product per step on floats, and its Jacobians
come from the features' closed-form derivative, batched over the horizon
(``jacobian_kernel``); a test checks them against Drake autodiff through ``dynamics`` to 1e-9.
``dynamics`` itself is generic over the scalar type, so autodiff and symbolic entries work.

The model has no physical parameters (``parameter_names = ()``): a change of the car shows in
the data, and ``update`` adapts the GPs online, one rank-1 update per sample.
"""

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from systems.learning.ssgp import SparseSpectrumGP, SsgpConfig
from systems.plants.bicycle import pose_rates

INPUT_NAMES = ("vx", "vy", "yaw_rate", "steering", "throttle")
"""The GPs' inputs, in order."""

OUTPUT_NAMES = ("vx_dot", "vy_dot", "yaw_acceleration")
"""The GPs' outputs, in order."""


def learning_inputs(states: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """``(n, 5)`` GP inputs from states ``(n, 6)`` and controls ``(n, 2)``."""
    return np.concatenate([np.asarray(states)[:, 3:6], np.asarray(controls)], axis=1)


class SsgpBicycleModel:
    """Kinematics plus three SSGP accelerations as a ``DynamicsModel`` (see the module).

    Args:
        config: Settings of each GP (their seeds are ``config.seed + k``).
    """

    num_states = 6
    num_controls = 2
    parameter_names: tuple[str, ...] = ()
    angle_indices = (2,)
    compiled_dynamics = None

    def __init__(self, config: SsgpConfig | None = None) -> None:
        config = SsgpConfig() if config is None else config
        config.validate()
        self.processes = [
            SparseSpectrumGP(len(INPUT_NAMES), _seeded(config, k)) for k in range(len(OUTPUT_NAMES))
        ]
        self._stacked: tuple | None = None

    # -- learning -------------------------------------------------------------------------

    def fit(self, inputs: np.ndarray, accelerations: np.ndarray) -> dict:
        """Fits the three GPs on ``inputs`` ``(n, 5)`` and ``accelerations`` ``(n, 3)``.

        Returns:
            Per output, the per-sample log marginal likelihood before and after the fit.
        """
        accelerations = np.asarray(accelerations, dtype=float)
        if accelerations.ndim != 2 or accelerations.shape[1] != len(OUTPUT_NAMES):
            raise ValueError(
                f"SsgpBicycleModel accelerations must have shape (n, 3), got {accelerations.shape}"
            )
        report = {
            name: process.fit(inputs, accelerations[:, k])
            for k, (name, process) in enumerate(zip(OUTPUT_NAMES, self.processes, strict=True))
        }
        self.refresh()
        return report

    def update(self, inputs: np.ndarray, accelerations: np.ndarray) -> None:
        """Adds one sample (``inputs (5,)``, ``accelerations (3,)``) to each GP (rank-1)."""
        for process, value in zip(self.processes, np.asarray(accelerations, float), strict=True):
            process.update(inputs, value)
        self.refresh()

    def refresh(self) -> None:
        """Stacks the GPs' current features and weights for the fast paths."""
        rows, offsets, blocks = [], [], []
        for process in self.processes:
            frequencies = process._frequency_matrix()
            amplitude = math.exp(process.log_signal_std) / math.sqrt(process.config.frequencies)
            rows.append(frequencies)
            offsets.append(frequencies @ process.input_mean)
            half = process.config.frequencies
            blocks.append((amplitude * process.weights[:half], amplitude * process.weights[half:]))
        frequencies = np.concatenate(rows)  # (M, 5), M = sum of m
        cosine_weights = np.zeros((frequencies.shape[0], len(OUTPUT_NAMES)))
        sine_weights = np.zeros_like(cosine_weights)
        start = 0
        for k, (cosine, sine) in enumerate(blocks):
            cosine_weights[start : start + len(cosine), k] = cosine
            sine_weights[start : start + len(sine), k] = sine
            start += len(cosine)
        self._stacked = (frequencies, np.concatenate(offsets), cosine_weights, sine_weights)

    # -- DynamicsModel --------------------------------------------------------------------

    def default_parameters(self) -> np.ndarray:
        """No physical parameters: an empty vector."""
        return np.zeros(0)

    def check_parameters(self, values: Mapping[str, float]) -> None:
        """Raises ValueError for any name (the model has no parameters)."""
        if values:
            raise ValueError(
                f"SsgpBicycleModel has no parameters (it learns from data), got {sorted(values)}"
            )

    def accelerations(self, inputs: Any) -> np.ndarray:
        """``(3, ...)`` means for inputs ``(5, ...)`` of any scalar type."""
        return np.stack([process.mean(inputs) for process in self.processes])

    def dynamics(self, state: Any, control: Any, parameters: Any = ()) -> np.ndarray:
        """``xdot`` ``(6, ...)`` for ``state`` ``(6, ...)``, ``control`` ``(2, ...)``."""
        state, control = np.asarray(state), np.asarray(control)
        if state.dtype != object and control.dtype != object and self._stacked is not None:
            return self._float_dynamics_array(state, control)
        inputs = np.concatenate([state[3:6], np.broadcast_to(control, (2, *state.shape[1:]))])
        return np.concatenate([pose_rates(state), self.accelerations(inputs)])

    def _float_dynamics_array(self, state: np.ndarray, control: np.ndarray) -> np.ndarray:
        frequencies, offsets, cosine_weights, sine_weights = self._require_stacked()
        inputs = np.concatenate([state[3:6], np.broadcast_to(control, (2, *state.shape[1:]))])
        flat = inputs.reshape(5, -1)
        angles = frequencies @ flat - offsets[:, None]
        values = cosine_weights.T @ np.cos(angles) + sine_weights.T @ np.sin(angles)
        return np.concatenate([pose_rates(state), values.reshape(3, *state.shape[1:])])

    def float_dynamics(self, state: list, control: list, parameters: list = ()) -> list:
        """``dynamics`` for one state on floats (the solver's rollouts)."""
        return self._float_dynamics_array(np.array(state), np.array(control)).tolist()

    def jacobian_kernel(self, states, controls, parameters, time_step, a_out, b_out) -> None:
        """Euler Jacobians ``A = I + dt df/dx`` ``(N, 6, 6)`` and ``B = dt df/du``
        ``(N, 6, 2)`` at the knots ``states (N, 6)``, ``controls (N, 2)``, written into
        ``a_out`` and ``b_out`` (the ``compiled_jacobians`` signature of
        ``systems.control.discretization.EulerDiscretization``)."""
        frequencies, offsets, cosine_weights, sine_weights = self._require_stacked()
        count = states.shape[0]
        inputs = np.concatenate([states[:, 3:6], controls], axis=1)  # (N, 5)
        angles = inputs @ frequencies.T - offsets  # (N, M)
        sine, cosine = np.sin(angles), np.cos(angles)
        # d/dz of sum_j c_j cos(a_j) + s_j sin(a_j), a = W z - b: (-c sin + s cos) W
        gradient = np.einsum("nm,mk,mi->nki", -sine, cosine_weights, frequencies) + np.einsum(
            "nm,mk,mi->nki", cosine, sine_weights, frequencies
        )  # (N, 3, 5)
        yaw, vx, vy = states[:, 2], states[:, 3], states[:, 4]
        cos_yaw, sin_yaw = np.cos(yaw), np.sin(yaw)
        jacobian = np.zeros((count, 6, 8))
        jacobian[:, 0, 2] = -vx * sin_yaw - vy * cos_yaw
        jacobian[:, 0, 3], jacobian[:, 0, 4] = cos_yaw, -sin_yaw
        jacobian[:, 1, 2] = vx * cos_yaw - vy * sin_yaw
        jacobian[:, 1, 3], jacobian[:, 1, 4] = sin_yaw, cos_yaw
        jacobian[:, 2, 5] = 1.0
        jacobian[:, 3:6, 3:8] = gradient
        a_out[:] = np.eye(6) + time_step * jacobian[:, :, :6]
        b_out[:] = time_step * jacobian[:, :, 6:]

    def _require_stacked(self) -> tuple:
        if self._stacked is None:
            raise RuntimeError("SsgpBicycleModel is not fitted: call fit (or update) first")
        return self._stacked


def _seeded(config: SsgpConfig, k: int) -> SsgpConfig:
    return dataclasses.replace(config, seed=config.seed + k)


__all__ = ["INPUT_NAMES", "OUTPUT_NAMES", "SsgpBicycleModel", "learning_inputs"]
