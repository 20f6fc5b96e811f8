"""The learner's mean policy as plain arrays, for compiled forecasts.

A forecast of the learner (``systems.forecast``) runs its policy dozens of times per decision,
so it cannot afford a torch call per step. ``MeanNetwork`` reads a trained dense policy (a
``BayesianMLP``, or a ``NormalizedPolicy`` around one) once and holds its deterministic pass as
float64 arrays: concrete dropout's masks are ``(1 - z) / (1 - p)``, whose expectation is 1, so
the pass without masks is the usual mean approximation of Monte-Carlo dropout (Gal and
Ghahramani 2016). ``systems.forecast.mean_control`` evaluates it compiled;
``MeanNetwork.__call__`` is the same pass in numpy, the reference a test compares with torch.
"""

import dataclasses

import numpy as np
import torch
from torch import nn

from systems.learning.dropout import ConcreteDropout
from systems.learning.models.mlp import BayesianMLP, NormalizedPolicy

ACTIVATION_CODES = {"relu": 0, "tanh": 1}
"""The activations the compiled pass implements, by ``BayesianMLPConfig.activation``."""


@dataclasses.dataclass(frozen=True)
class MeanNetwork:
    """A dense policy's deterministic pass in raw units.

    Attributes:
        weights: Every layer's ``(outputs, inputs)`` matrix, flattened and concatenated.
        biases: Every layer's bias, concatenated.
        widths: ``[inputs, hidden..., 2 * controls]`` (the last layer's second half is the log
            variance, which the mean pass skips).
        input_mean, input_std: The observation's normalisation.
        output_mean, output_std: The control's normalisation.
        activation: ``ACTIVATION_CODES`` entry of the hidden layers.
    """

    weights: np.ndarray
    biases: np.ndarray
    widths: np.ndarray
    input_mean: np.ndarray
    input_std: np.ndarray
    output_mean: np.ndarray
    output_std: np.ndarray
    activation: int

    @property
    def num_inputs(self) -> int:
        """The observation's size."""
        return int(self.widths[0])

    @property
    def num_controls(self) -> int:
        """The mean's size."""
        return int(self.widths[-1]) // 2

    @classmethod
    def from_model(cls, model: nn.Module) -> "MeanNetwork":
        """Reads ``model``'s weights (a ``BayesianMLP`` or a ``NormalizedPolicy`` around one).

        Raises:
            TypeError: Another kind of network, or an activation the pass lacks.
        """
        core = model.core if isinstance(model, NormalizedPolicy) else model
        if not isinstance(core, BayesianMLP):
            raise TypeError(
                f"MeanNetwork reads a BayesianMLP or a NormalizedPolicy around one, got "
                f"{type(core).__name__}"
            )
        activation = core.config.activation
        if activation not in ACTIVATION_CODES:
            raise TypeError(
                f"MeanNetwork implements activations {sorted(ACTIVATION_CODES)}, got {activation!r}"
            )
        layers = [_linear(layer) for layer in [*core.hidden, core.output]]
        inputs, outputs = core.config.input_dim, 2 * core.config.output_dim
        if isinstance(model, NormalizedPolicy):
            stats = [model.obs_mean, model.obs_std, model.target_mean, model.target_std]
        else:
            stats = [torch.zeros(inputs), torch.ones(inputs)]
            stats += [torch.zeros(outputs // 2), torch.ones(outputs // 2)]
        arrays = [s.detach().double().cpu().numpy().reshape(-1).copy() for s in stats]
        return cls(
            weights=np.concatenate([w.reshape(-1) for w, _ in layers]),
            biases=np.concatenate([b for _, b in layers]),
            widths=np.array([inputs, *[b.size for _, b in layers]], dtype=np.int64),
            input_mean=arrays[0],
            input_std=arrays[1],
            output_mean=arrays[2],
            output_std=arrays[3],
            activation=ACTIVATION_CODES[activation],
        )

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        """The mean control of one observation (numpy; the reference of ``mean_control``)."""
        h = (np.asarray(observation, dtype=float) - self.input_mean) / self.input_std
        w_at, b_at = 0, 0
        for index in range(self.widths.size - 1):
            rows, cols = int(self.widths[index + 1]), int(self.widths[index])
            matrix = self.weights[w_at : w_at + rows * cols].reshape(rows, cols)
            h = matrix @ h + self.biases[b_at : b_at + rows]
            w_at, b_at = w_at + rows * cols, b_at + rows
            if index < self.widths.size - 2:
                h = np.maximum(h, 0.0) if self.activation == 0 else np.tanh(h)
        controls = self.num_controls
        return h[:controls] * self.output_std + self.output_mean


def _linear(layer: nn.Module) -> tuple[np.ndarray, np.ndarray]:
    """``(weight, bias)`` of a dense layer (inside its concrete dropout)."""
    inner = layer.layer if isinstance(layer, ConcreteDropout) else layer
    if not isinstance(inner, nn.Linear):
        raise TypeError(f"MeanNetwork reads dense layers, got {type(inner).__name__}")
    weight = inner.weight.detach().double().cpu().numpy()
    bias = inner.bias.detach().double().cpu().numpy()
    return weight, bias
