"""The rally car's learned model for the expert: exact kinematics plus SSGP accelerations.

``SsgpBicycleModel`` implements ``systems.plants.model.DynamicsModel`` for the bicycle's state
``[x, y, yaw, vx, vy, yaw_rate]`` and inputs ``[steering, throttle]``: the pose rates are the
kinematics (``systems.plants.bicycle.pose_rates``, exact), and ``d/dt (vx, vy, yaw_rate)`` are
the means of three sparse spectrum GPs (``systems.learning.ssgp``) of the inputs
``z = [vx, vy, yaw_rate, steering, throttle]`` (Pan & Theodorou 2017). The three GPs are fitted
on the same inputs, so they share the input scaling; each has its own frequencies and
hyperparameters.

For the expert the three are stacked into one feature map and packed into the model's
parameter vector (``refresh`` after every fit or update; ``pack_layout`` gives the layout):
the expert keeps that vector in its context as it keeps a physical model's parameters, its
rollouts run compiled (``ssgp_bicycle_compiled``, a ``numba.cfunc`` of the packed vector) and
its Jacobians come from the features' closed-form derivative, batched over the horizon
(``jacobian_kernel``); tests check both against the generic ``dynamics`` and Drake autodiff
through it (to 1e-12 and 1e-9). ``dynamics`` itself is generic over the scalar type, so
autodiff and symbolic entries work. A change of the car shows in the data: ``update`` adapts
the GPs online, one rank-1 update per sample, and ``default_parameters`` is the new vector
the expert is given (``DdpMpcController.set_model_parameters``).
"""

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numba
import numpy as np

from systems.learning.ssgp import SparseSpectrumGP, SsgpConfig
from systems.plants.bicycle import pose_rates
from systems.plants.model import COMPILED_DYNAMICS_SIGNATURE

INPUT_NAMES = ("vx", "vy", "yaw_rate", "steering", "throttle")
"""The GPs' inputs, in order."""

OUTPUT_NAMES = ("vx_dot", "vy_dot", "yaw_acceleration")
"""The GPs' outputs, in order."""


def learning_inputs(states: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """``(n, 5)`` GP inputs from states ``(n, 6)`` and controls ``(n, 2)``."""
    return np.concatenate([np.asarray(states)[:, 3:6], np.asarray(controls)], axis=1)


def pack_layout(frequencies: int) -> dict[str, slice]:
    """Where each stacked array sits in the packed vector of ``frequencies`` (``M``) rows:
    ``W (M, 5)``, ``offsets (M,)``, cosine and sine weights ``(M, 3)`` each."""
    sizes = {"frequencies": 5 * frequencies, "offsets": frequencies, "cosine": 3 * frequencies}
    sizes["sine"] = 3 * frequencies
    layout, start = {}, 1  # entry 0 holds M
    for name, size in sizes.items():
        layout[name] = slice(start, start + size)
        start += size
    return layout


def _unpack(parameters: np.ndarray) -> tuple[np.ndarray, ...]:
    count = int(parameters[0])
    layout = pack_layout(count)
    return (
        parameters[layout["frequencies"]].reshape(count, 5),
        parameters[layout["offsets"]],
        parameters[layout["cosine"]].reshape(count, 3),
        parameters[layout["sine"]].reshape(count, 3),
    )


@numba.cfunc(COMPILED_DYNAMICS_SIGNATURE, cache=True)
def ssgp_bicycle_compiled(state, control, parameters, out) -> None:
    """The model's ``xdot`` for one state from its packed vector, compiled (the expert's
    rollouts): kinematics plus ``sum_j c_j cos(a_j) + s_j sin(a_j)``, ``a = W z - offsets``."""
    count = int(parameters[0])
    base_w, base_o = 1, 1 + 5 * count
    base_c, base_s = base_o + count, base_o + 4 * count
    z0, z1, z2, z3, z4 = state[3], state[4], state[5], control[0], control[1]
    a0 = a1 = a2 = 0.0
    for j in range(count):
        w = base_w + 5 * j
        angle = (
            parameters[w] * z0
            + parameters[w + 1] * z1
            + parameters[w + 2] * z2
            + parameters[w + 3] * z3
            + parameters[w + 4] * z4
            - parameters[base_o + j]
        )
        cosine, sine = math.cos(angle), math.sin(angle)
        c, s = base_c + 3 * j, base_s + 3 * j
        a0 += parameters[c] * cosine + parameters[s] * sine
        a1 += parameters[c + 1] * cosine + parameters[s + 1] * sine
        a2 += parameters[c + 2] * cosine + parameters[s + 2] * sine
    yaw, vx, vy = state[2], state[3], state[4]
    out[0] = vx * math.cos(yaw) - vy * math.sin(yaw)
    out[1] = vx * math.sin(yaw) + vy * math.cos(yaw)
    out[2] = state[5]
    out[3] = a0
    out[4] = a1
    out[5] = a2


class SsgpBicycleModel:
    """Kinematics plus three SSGP accelerations as a ``DynamicsModel`` (see the module).

    Args:
        config: Settings of each GP (their seeds are ``config.seed + k``).
    """

    num_states = 6
    num_controls = 2
    angle_indices = (2,)
    compiled_dynamics = ssgp_bicycle_compiled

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
        self._stacked = self._stack([process.weights for process in self.processes])
        self._packed = _pack(self._stacked)

    def packed_parameters(self, weights: Sequence[np.ndarray]) -> np.ndarray:
        """The packed vector (``pack_layout``) with ``weights`` (each GP's ``alpha``, ``(2m,)``)
        in place of the fitted ones; the features are the fitted model's."""
        if len(weights) != len(self.processes):
            raise ValueError(f"packed_parameters needs {len(self.processes)} weight vectors")
        return _pack(self._stack(weights))

    def _stack(self, weights: Sequence[np.ndarray]) -> tuple:
        rows, offsets, blocks = [], [], []
        for process, alpha in zip(self.processes, weights, strict=True):
            frequencies = process.frequency_matrix()
            amplitude = math.exp(process.log_signal_std) / math.sqrt(process.config.frequencies)
            rows.append(frequencies)
            offsets.append(frequencies @ process.input_mean)
            half = process.config.frequencies
            blocks.append((amplitude * alpha[:half], amplitude * alpha[half:]))
        frequencies = np.concatenate(rows)  # (M, 5), M = sum of m
        cosine_weights = np.zeros((frequencies.shape[0], len(OUTPUT_NAMES)))
        sine_weights = np.zeros_like(cosine_weights)
        start = 0
        for k, (cosine, sine) in enumerate(blocks):
            cosine_weights[start : start + len(cosine), k] = cosine
            sine_weights[start : start + len(sine), k] = sine
            start += len(cosine)
        return frequencies, np.concatenate(offsets), cosine_weights, sine_weights

    # -- DynamicsModel --------------------------------------------------------------------

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """Names of the packed vector's entries (``ssgp[0]``, ...): the learned model has no
        physical parameters, its parameters are the fitted features and weights."""
        return tuple(f"ssgp[{i}]" for i in range(len(self._require_packed())))

    def default_parameters(self) -> np.ndarray:
        """The packed vector of the current fit (see ``pack_layout``)."""
        return self._require_packed().copy()

    def check_parameters(self, values: Mapping[str, float]) -> None:
        """Raises ValueError for a name that is not a packed entry or a non-finite value
        (a physical parameter such as ``friction`` is not one: the model learns it)."""
        names = set(self.parameter_names)
        for name, value in values.items():
            if name not in names:
                raise ValueError(
                    f"SsgpBicycleModel has no parameter {name!r}: its parameters are the packed "
                    "SSGP features and weights (ssgp[i]); it learns physical changes from data"
                )
            if not np.isfinite(float(value)):
                raise ValueError(f"SsgpBicycleModel parameter {name} must be finite, got {value!r}")

    def accelerations(self, inputs: Any) -> np.ndarray:
        """``(3, ...)`` means for inputs ``(5, ...)`` of any scalar type."""
        return np.stack([process.mean(inputs) for process in self.processes])

    def dynamics(self, state: Any, control: Any, parameters: Any = None) -> np.ndarray:
        """``xdot`` ``(6, ...)`` for ``state`` ``(6, ...)``, ``control`` ``(2, ...)``.

        Float inputs use the packed ``parameters`` (``None``: the current fit's), as the
        expert's rollouts do; object entries (autodiff, symbolic) go through the GPs' generic
        means of the current fit."""
        state, control = np.asarray(state), np.asarray(control)
        if state.dtype != object and control.dtype != object and self._stacked is not None:
            packed = self._packed if parameters is None else np.asarray(parameters, float)
            return self._float_dynamics_array(state, control, _unpack(packed))
        inputs = np.concatenate([state[3:6], np.broadcast_to(control, (2, *state.shape[1:]))])
        return np.concatenate([pose_rates(state), self.accelerations(inputs)])

    @staticmethod
    def _float_dynamics_array(state: np.ndarray, control: np.ndarray, stacked) -> np.ndarray:
        frequencies, offsets, cosine_weights, sine_weights = stacked
        inputs = np.concatenate([state[3:6], np.broadcast_to(control, (2, *state.shape[1:]))])
        flat = inputs.reshape(5, -1)
        angles = frequencies @ flat - offsets[:, None]
        values = cosine_weights.T @ np.cos(angles) + sine_weights.T @ np.sin(angles)
        return np.concatenate([pose_rates(state), values.reshape(3, *state.shape[1:])])

    def float_dynamics(self, state: list, control: list, parameters=None) -> list:
        """``xdot`` for one state on floats from the packed ``parameters`` (default the current
        fit's), by the compiled formula."""
        packed = self._require_packed() if parameters is None else np.asarray(parameters, float)
        out = np.empty(6)
        ssgp_bicycle_compiled(np.asarray(state, float), np.asarray(control, float), packed, out)
        return out.tolist()

    def jacobian_kernel(self, states, controls, parameters, time_step, a_out, b_out) -> None:
        """Euler Jacobians ``A = I + dt df/dx`` ``(N, 6, 6)`` and ``B = dt df/du``
        ``(N, 6, 2)`` at the knots ``states (N, 6)``, ``controls (N, 2)``, written into
        ``a_out`` and ``b_out`` (the ``compiled_jacobians`` signature of
        ``systems.control.discretization.EulerDiscretization``), from the packed
        ``parameters`` (``None``: the current fit's)."""
        packed = self._require_packed() if parameters is None else np.asarray(parameters, float)
        frequencies, offsets, cosine_weights, sine_weights = _unpack(packed)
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

    def _require_packed(self) -> np.ndarray:
        self._require_stacked()
        return self._packed


def _pack(stacked: tuple) -> np.ndarray:
    return np.concatenate([[float(len(stacked[0]))], *(array.reshape(-1) for array in stacked)])


def _seeded(config: SsgpConfig, k: int) -> SsgpConfig:
    return dataclasses.replace(config, seed=config.seed + k)


__all__ = [
    "INPUT_NAMES",
    "OUTPUT_NAMES",
    "SsgpBicycleModel",
    "learning_inputs",
    "pack_layout",
    "ssgp_bicycle_compiled",
]
