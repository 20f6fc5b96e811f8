"""Bayesian neural-network policy for safe imitation of an MPC expert.

This module implements the learning side of "Safe end-to-end imitation learning
for model predictive control" (Lee, Saigol, Theodorou): a network whose weight
layers are each preceded by Concrete Dropout (Gal, Hron & Kendall, 2017) and
whose output is heteroscedastic (a mean and a log-variance per output
dimension). Monte-Carlo dropout at test time gives an epistemic variance, the
log-variance head an aleatoric variance; the policy system uses their sum to
decide when to hand control back to the MPC expert.

Contents:

* :class:`ConcreteDropout`, :class:`SpatialConcreteDropout` -- dropout layers
  with a learned drop probability; they wrap a weight layer and drop its input.
* :class:`BayesianMLP` (+ :class:`BayesianMLPConfig`) -- the dense policy.
* :class:`NormalizedPolicy` -- wraps a network trained in normalised units so
  that it maps raw observations to raw-unit mean and log-variance.
* :func:`heteroscedastic_loss`, :func:`gaussian_nll` -- training loss / metric.
* :func:`mc_predict` (one batched forward pass) and
  :func:`mc_predict_sequential` (K passes; benchmark baseline).
* :func:`train_bayesian_policy` with :class:`TrainingConfig` and
  :class:`TrainingResult`.
* :func:`save_checkpoint` / :func:`load_checkpoint` (atomic, ``weights_only``
  loading, :class:`CheckpointError` on any problem).

The design leaves room for a convolutional policy: :func:`mc_predict` works for
any module that maps a ``(batch, ...)`` input to ``(mean, log_var)``, the
spatial dropout accepts any ``(batch, channels, *spatial)`` input, and further
model types can be made checkpointable with :func:`register_model_type`.
"""

import copy
import math
import numbers
import os
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

__all__ = [
    "CHECKPOINT_FORMAT_VERSION",
    "DropoutVGG",
    "DropoutVGGConfig",
    "mc_predict_head",
    "BayesianMLP",
    "BayesianMLPConfig",
    "CheckpointError",
    "ConcreteDropout",
    "MCPrediction",
    "NormalizedPolicy",
    "PerceptionControlPolicy",
    "PerceptionEnsemble",
    "SpatialConcreteDropout",
    "TrainingConfig",
    "TrainingHistory",
    "TrainingResult",
    "build_model_from_config",
    "concrete_dropout_layers",
    "dropout_sampling",
    "gaussian_nll",
    "beta_heteroscedastic_loss",
    "faithful_heteroscedastic_loss",
    "heteroscedastic_loss",
    "load_checkpoint",
    "mc_predict",
    "mc_predict_sequential",
    "register_model_type",
    "save_checkpoint",
    "set_dropout_sampling",
    "set_regularizers",
    "total_regularization",
    "train_bayesian_policy",
]

_EPS = 1e-7
_LOG_2PI = math.log(2.0 * math.pi)


def _logit(p: float) -> float:
    return math.log(p) - math.log1p(-p)


def _check_probability(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and 0.0 < float(value) < 1.0):
        raise ValueError(f"{name} must be a float in (0, 1), got {value!r}")


def _check_non_negative(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
        raise ValueError(f"{name} must be a finite float >= 0, got {value!r}")


def _check_positive_int(name: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")


# --------------------------------------------------------------------------
# Concrete dropout
# --------------------------------------------------------------------------


class ConcreteDropout(nn.Module):
    """Dense Concrete Dropout wrapped around a weight layer.

    The forward pass multiplies the wrapped layer's *input* by a relaxed
    Bernoulli mask and then calls the layer::

        z = sigmoid((log p - log(1-p) + log u - log(1-u)) / t),  u ~ U(0, 1)
        y = layer(x * (1 - z) / (1 - p))

    (``eps = 1e-7`` inside every logarithm; ``z`` close to 1 means "dropped").
    One independent mask value is drawn per element of ``x`` (any rank).
    ``p = sigmoid(p_logit)`` with ``p_logit`` a learned scalar parameter.

    Regulariser (:meth:`regularization`)::

        weight_regularizer * sum(theta^2) / (1 - p)
            + dropout_regularizer * K * (p log p + (1 - p) log(1 - p))

    where ``theta`` are **all parameters of the wrapped layer, weights and
    biases** (as in Gal's reference PyTorch code; the reference Keras code
    uses the kernel only) and ``K`` is the number of input features. With
    ``N`` the training-set size and ``l`` a prior length-scale, use
    ``weight_regularizer = l**2 / N`` and ``dropout_regularizer = 2 / N``.

    Sampling is controlled by the ``sample`` attribute only, *not* by
    ``train()``/``eval()``: while ``sample`` is true (the default) masks are
    drawn in both modes (MC dropout). With ``sample = False`` no mask is
    applied; because of the inverted-dropout rescaling this is the
    expectation of the (hard) Bernoulli mask. The relaxed mask's mean differs
    from 1 by about 0.15 % at ``t = 0.1`` (and by up to ~5 % at ``t = 2/3``).

    Args:
        layer: The weight layer to wrap (e.g. ``nn.Linear``).
        weight_regularizer: ``l**2 / N`` coefficient of the weight term.
        dropout_regularizer: ``2 / N`` coefficient of the entropy term.
        init_p: Initial drop probability, in (0, 1).
        temperature: Concrete relaxation temperature (0.1 for dense).
        in_features: Number of input features ``K``; inferred from
            ``layer.in_features`` when omitted.
    """

    default_temperature: float = 0.1

    def __init__(
        self,
        layer: nn.Module,
        weight_regularizer: float = 1e-6,
        dropout_regularizer: float = 1e-5,
        init_p: float = 0.1,
        temperature: float | None = None,
        in_features: int | None = None,
    ) -> None:
        super().__init__()
        _check_non_negative("weight_regularizer", weight_regularizer)
        _check_non_negative("dropout_regularizer", dropout_regularizer)
        _check_probability("init_p", init_p)
        temperature = self.default_temperature if temperature is None else temperature
        if not (math.isfinite(temperature) and temperature > 0):
            raise ValueError(f"temperature must be a finite float > 0, got {temperature!r}")
        if in_features is None:
            in_features = self._infer_in_features(layer)
        _check_positive_int("in_features", in_features)
        self.layer = layer
        self.weight_regularizer = float(weight_regularizer)
        self.dropout_regularizer = float(dropout_regularizer)
        self.temperature = float(temperature)
        self.in_features = int(in_features)
        self.sample: bool = True
        self.p_logit = nn.Parameter(torch.tensor(_logit(float(init_p))))

    @staticmethod
    def _infer_in_features(layer: nn.Module) -> int:
        value = getattr(layer, "in_features", None)
        if value is None:
            raise ValueError(
                f"cannot infer in_features from {type(layer).__name__}; pass in_features"
            )
        return int(value)

    @property
    def p(self) -> torch.Tensor:
        """Drop probability as a differentiable 0-d tensor."""
        return torch.sigmoid(self.p_logit)

    @property
    def dropout_probability(self) -> float:
        """Current drop probability ``p`` as a Python float."""
        return float(torch.sigmoid(self.p_logit.detach()).item())

    def _noise_shape(self, x: torch.Tensor) -> tuple[int, ...]:
        return tuple(x.shape)

    def sample_mask(self, x: torch.Tensor) -> torch.Tensor:
        """Draw the rescaled multiplicative mask ``(1 - z) / (1 - p)``.

        Args:
            x: Input the mask is meant for (its shape, dtype and device are used).

        Returns:
            Mask broadcastable to ``x`` (shape ``x.shape`` for the dense layer).
        """
        p = self.p.to(x.dtype)
        u = torch.rand(self._noise_shape(x), dtype=x.dtype, device=x.device)
        drop_logit = (
            torch.log(p + _EPS)
            - torch.log(1.0 - p + _EPS)
            + torch.log(u + _EPS)
            - torch.log(1.0 - u + _EPS)
        )
        z = torch.sigmoid(drop_logit / self.temperature)
        return (1.0 - z) / (1.0 - p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the dropout mask (if sampling) to ``x`` and call the layer.

        Args:
            x: Input of the wrapped layer.

        Returns:
            Output of the wrapped layer.
        """
        if self.sample:
            x = x * self.sample_mask(x)
        return self.layer(x)

    def regularization(self) -> torch.Tensor:
        """Concrete-dropout regulariser (weights and biases of the wrapped layer).

        Returns:
            0-d tensor ``wr * sum(theta^2) / (1 - p) + dr * K * (p log p + (1-p) log(1-p))``.
        """
        p = self.p
        sum_sq = torch.zeros((), dtype=p.dtype, device=p.device)
        for param in self.layer.parameters():
            sum_sq = sum_sq + param.pow(2).sum().to(p.dtype)
        weight_term = self.weight_regularizer * sum_sq / (1.0 - p)
        # log p and log(1-p) via logsigmoid: exact and finite for any logit.
        neg_entropy = p * nn.functional.logsigmoid(self.p_logit) + (
            1.0 - p
        ) * nn.functional.logsigmoid(-self.p_logit)
        return weight_term + self.dropout_regularizer * self.in_features * neg_entropy

    def extra_repr(self) -> str:
        return (
            f"p={self.dropout_probability:.4f}, temperature={self.temperature:.4g}, "
            f"in_features={self.in_features}, sample={self.sample}"
        )


class SpatialConcreteDropout(ConcreteDropout):
    """Channel-wise (spatial) Concrete Dropout for convolutional layers.

    Identical to :class:`ConcreteDropout` except that one mask value is drawn
    per (sample, channel) and broadcast over all spatial positions: for an
    input ``(B, C, H, W)`` the mask has shape ``(B, C, 1, 1)`` (any number of
    spatial dims is accepted). The default temperature is 2/3 and ``K`` in
    the regulariser is the number of input channels (``layer.in_channels``).

    Args:
        layer: The weight layer to wrap (e.g. ``nn.Conv2d``).
        weight_regularizer: ``l**2 / N`` coefficient of the weight term.
        dropout_regularizer: ``2 / N`` coefficient of the entropy term.
        init_p: Initial drop probability, in (0, 1).
        temperature: Concrete relaxation temperature (2/3 by default).
        in_features: Number of input channels ``K``; inferred from
            ``layer.in_channels`` when omitted.
    """

    default_temperature: float = 2.0 / 3.0

    @staticmethod
    def _infer_in_features(layer: nn.Module) -> int:
        value = getattr(layer, "in_channels", None)
        if value is None:
            raise ValueError(
                f"cannot infer in_channels from {type(layer).__name__}; pass in_features"
            )
        return int(value)

    def _noise_shape(self, x: torch.Tensor) -> tuple[int, ...]:
        if x.ndim < 3:
            raise ValueError(
                "SpatialConcreteDropout expects input of shape (batch, channels, *spatial), "
                f"got {tuple(x.shape)}"
            )
        return (x.shape[0], x.shape[1]) + (1,) * (x.ndim - 2)


def concrete_dropout_layers(model: nn.Module) -> list[ConcreteDropout]:
    """All concrete dropout layers of ``model`` in module order.

    Args:
        model: Any module.

    Returns:
        List of the :class:`ConcreteDropout` (incl. spatial) submodules.
    """
    return [m for m in model.modules() if isinstance(m, ConcreteDropout)]


def total_regularization(model: nn.Module) -> torch.Tensor:
    """Sum of the regularisers of every concrete dropout layer of ``model``.

    Args:
        model: Any module.

    Returns:
        0-d tensor (zero if the model has no concrete dropout layer).
    """
    layers = concrete_dropout_layers(model)
    if not layers:
        return torch.zeros(())
    return torch.stack([layer.regularization() for layer in layers]).sum()


def set_dropout_sampling(model: nn.Module, enabled: bool) -> None:
    """Switch MC dropout sampling on or off in every concrete dropout layer.

    Args:
        model: Any module.
        enabled: ``True`` to sample masks, ``False`` for deterministic mode.
    """
    for layer in concrete_dropout_layers(model):
        layer.sample = bool(enabled)


@contextmanager
def dropout_sampling(model: nn.Module, enabled: bool) -> Iterator[nn.Module]:
    """Context manager that sets dropout sampling and restores each layer's flag.

    Args:
        model: Any module.
        enabled: Sampling state inside the context.

    Returns:
        A context manager yielding ``model``.
    """
    layers = concrete_dropout_layers(model)
    previous = [layer.sample for layer in layers]
    try:
        for layer in layers:
            layer.sample = bool(enabled)
        yield model
    finally:
        for layer, flag in zip(layers, previous, strict=True):
            layer.sample = flag


def set_regularizers(
    model: nn.Module, weight_regularizer: float, dropout_regularizer: float
) -> None:
    """Set the regulariser coefficients of every concrete dropout layer.

    Uses ``model.set_regularizers`` when the model defines it (so that its
    config stays in sync), else updates the layers directly.

    Args:
        model: Any module.
        weight_regularizer: ``l**2 / N``.
        dropout_regularizer: ``2 / N``.
    """
    _check_non_negative("weight_regularizer", weight_regularizer)
    _check_non_negative("dropout_regularizer", dropout_regularizer)
    method = getattr(model, "set_regularizers", None)
    if callable(method):
        method(weight_regularizer, dropout_regularizer)
        return
    for layer in concrete_dropout_layers(model):
        layer.weight_regularizer = float(weight_regularizer)
        layer.dropout_regularizer = float(dropout_regularizer)


# --------------------------------------------------------------------------
# Dense Bayesian policy
# --------------------------------------------------------------------------

_ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "elu": nn.ELU,
    "gelu": nn.GELU,
    "silu": nn.SiLU,
    "softplus": nn.Softplus,
}


@dataclass(frozen=True)
class BayesianMLPConfig:
    """Architecture and regulariser settings of :class:`BayesianMLP`.

    Only plain types, so :meth:`to_dict` output loads with ``weights_only``.

    Args:
        input_dim: Number of input features.
        output_dim: Dimension of the predicted mean (the net has 2x outputs).
        hidden_sizes: Widths of the hidden layers.
        activation: One of ``relu``, ``tanh``, ``elu``, ``gelu``, ``silu``, ``softplus``.
        weight_regularizer: ``l**2 / N`` for every dropout layer.
        dropout_regularizer: ``2 / N`` for every dropout layer.
        init_dropout_p: Initial drop probability of every dropout layer.
    """

    input_dim: int
    output_dim: int
    hidden_sizes: tuple[int, ...] = (128, 128)
    activation: str = "relu"
    weight_regularizer: float = 1e-6
    dropout_regularizer: float = 1e-5
    init_dropout_p: float = 0.1

    def __post_init__(self) -> None:
        _check_positive_int("input_dim", self.input_dim)
        _check_positive_int("output_dim", self.output_dim)
        hidden = tuple(self.hidden_sizes)
        for width in hidden:
            _check_positive_int("hidden_sizes entries", width)
        # Normalise to plain Python types so to_dict() is weights_only-loadable.
        object.__setattr__(self, "input_dim", int(self.input_dim))
        object.__setattr__(self, "output_dim", int(self.output_dim))
        object.__setattr__(self, "hidden_sizes", tuple(int(w) for w in hidden))
        if self.activation not in _ACTIVATIONS:
            raise ValueError(
                f"activation must be one of {sorted(_ACTIVATIONS)}, got {self.activation!r}"
            )
        _check_non_negative("weight_regularizer", self.weight_regularizer)
        _check_non_negative("dropout_regularizer", self.dropout_regularizer)
        _check_probability("init_dropout_p", self.init_dropout_p)
        object.__setattr__(self, "weight_regularizer", float(self.weight_regularizer))
        object.__setattr__(self, "dropout_regularizer", float(self.dropout_regularizer))
        object.__setattr__(self, "init_dropout_p", float(self.init_dropout_p))

    def to_dict(self) -> dict[str, Any]:
        """Plain-type dictionary (``hidden_sizes`` as a list).

        Returns:
            Dictionary accepted by :meth:`from_dict`.
        """
        data = asdict(self)
        data["hidden_sizes"] = list(self.hidden_sizes)
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "BayesianMLPConfig":
        """Build a config from :meth:`to_dict` output.

        Args:
            data: Mapping with the config fields.

        Returns:
            The config.

        Raises:
            ValueError: On unknown keys, missing required keys or invalid values.
        """
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown BayesianMLPConfig keys: {sorted(unknown)}")
        missing = {"input_dim", "output_dim"} - set(data)
        if missing:
            raise ValueError(f"missing BayesianMLPConfig keys: {sorted(missing)}")
        kwargs = dict(data)
        if "hidden_sizes" in kwargs:
            kwargs["hidden_sizes"] = tuple(kwargs["hidden_sizes"])
        return cls(**kwargs)


class BayesianMLP(nn.Module):
    """MLP with concrete dropout before every weight layer and a heteroscedastic head.

    Layout: ``[CD(Linear) -> act] * len(hidden_sizes) -> CD(Linear)`` where the
    last layer has ``2 * output_dim`` outputs: the first half is the mean, the
    second half the log-variance. Dropout is applied to the network input too.

    Args:
        input_dim: Number of input features (ignored if ``config`` is given).
        output_dim: Dimension of the mean (ignored if ``config`` is given).
        hidden_sizes: Hidden-layer widths.
        activation: Activation name (see :class:`BayesianMLPConfig`).
        weight_regularizer: ``l**2 / N``.
        dropout_regularizer: ``2 / N``.
        init_dropout_p: Initial drop probability.
        config: Full config; overrides the other arguments when given.
    """

    def __init__(
        self,
        input_dim: int | None = None,
        output_dim: int | None = None,
        hidden_sizes: tuple[int, ...] = (128, 128),
        activation: str = "relu",
        weight_regularizer: float = 1e-6,
        dropout_regularizer: float = 1e-5,
        init_dropout_p: float = 0.1,
        *,
        config: BayesianMLPConfig | None = None,
    ) -> None:
        super().__init__()
        if config is None:
            if input_dim is None or output_dim is None:
                raise ValueError("BayesianMLP needs input_dim and output_dim (or config)")
            config = BayesianMLPConfig(
                input_dim=input_dim,
                output_dim=output_dim,
                hidden_sizes=tuple(hidden_sizes),
                activation=activation,
                weight_regularizer=weight_regularizer,
                dropout_regularizer=dropout_regularizer,
                init_dropout_p=init_dropout_p,
            )
        self.config = config
        widths = [config.input_dim, *config.hidden_sizes]
        self.hidden = nn.ModuleList(
            ConcreteDropout(
                nn.Linear(w_in, w_out),
                weight_regularizer=config.weight_regularizer,
                dropout_regularizer=config.dropout_regularizer,
                init_p=config.init_dropout_p,
            )
            for w_in, w_out in zip(widths[:-1], widths[1:], strict=True)
        )
        self.activation = _ACTIVATIONS[config.activation]()
        self.output = ConcreteDropout(
            nn.Linear(widths[-1], 2 * config.output_dim),
            weight_regularizer=config.weight_regularizer,
            dropout_regularizer=config.dropout_regularizer,
            init_p=config.init_dropout_p,
        )

    @property
    def input_shape(self) -> tuple[int, ...]:
        """Shape of one input sample, ``(input_dim,)``."""
        return (self.config.input_dim,)

    @property
    def output_dim(self) -> int:
        """Dimension of the predicted mean."""
        return self.config.output_dim

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Predict mean and log-variance.

        Args:
            x: Inputs of shape ``(batch, input_dim)``.

        Returns:
            ``(mean, log_var)``, each of shape ``(batch, output_dim)``.

        Raises:
            ValueError: If ``x`` does not have shape ``(batch, input_dim)``.
        """
        if x.ndim != 2 or x.shape[1] != self.config.input_dim:
            raise ValueError(
                f"x must have shape (batch, {self.config.input_dim}), got {tuple(x.shape)}"
            )
        h = x
        for layer in self.hidden:
            h = self.activation(layer(h))
        out = self.output(h)
        d = self.config.output_dim
        return out[:, :d], out[:, d:]

    def regularization(self) -> torch.Tensor:
        """Sum of the concrete dropout regularisers of all layers.

        Returns:
            0-d tensor.
        """
        return total_regularization(self)

    def dropout_probabilities(self) -> list[float]:
        """Drop probability of every dropout layer, input layer first.

        Returns:
            ``len(hidden_sizes) + 1`` floats.
        """
        return [layer.dropout_probability for layer in concrete_dropout_layers(self)]

    def set_regularizers(self, weight_regularizer: float, dropout_regularizer: float) -> None:
        """Set ``wr``/``dr`` of every layer and record them in ``config``.

        Args:
            weight_regularizer: ``l**2 / N``.
            dropout_regularizer: ``2 / N``.
        """
        self.config = replace(
            self.config,
            weight_regularizer=weight_regularizer,
            dropout_regularizer=dropout_regularizer,
        )
        for layer in concrete_dropout_layers(self):
            layer.weight_regularizer = self.config.weight_regularizer
            layer.dropout_regularizer = self.config.dropout_regularizer

    def model_config(self) -> dict[str, Any]:
        """Plain-type description used by :func:`save_checkpoint`.

        Returns:
            ``{"type": "BayesianMLP", "config": config.to_dict()}``.
        """
        return {"type": "BayesianMLP", "config": self.config.to_dict()}


class NormalizedPolicy(nn.Module):
    """Wrap a network trained on normalised data so it works in raw units.

    ``forward(x)`` computes ``(mean_n, log_var_n) = core((x - obs_mean) / obs_std)``
    and returns ``mean = mean_n * target_std + target_mean`` and
    ``log_var = log_var_n + 2 log(target_std)``. The statistics are buffers,
    so they are saved with the ``state_dict``.

    Args:
        core: Network mapping normalised inputs to normalised ``(mean, log_var)``;
            must provide ``model_config()`` to be checkpointable.
        obs_mean: Per-feature observation mean, shape ``obs_shape``.
        obs_std: Per-feature observation std (> 0), shape ``obs_shape``.
        target_mean: Target mean, shape ``(output_dim,)``.
        target_std: Target std (> 0), shape ``(output_dim,)``.
    """

    obs_mean: torch.Tensor
    obs_std: torch.Tensor
    target_mean: torch.Tensor
    target_std: torch.Tensor

    def __init__(
        self,
        core: nn.Module,
        obs_mean: torch.Tensor | np.ndarray,
        obs_std: torch.Tensor | np.ndarray,
        target_mean: torch.Tensor | np.ndarray,
        target_std: torch.Tensor | np.ndarray,
    ) -> None:
        super().__init__()
        stats = {
            "obs_mean": obs_mean,
            "obs_std": obs_std,
            "target_mean": target_mean,
            "target_std": target_std,
        }
        tensors = {
            k: torch.as_tensor(v, dtype=torch.float32).detach().cpu().clone()
            for k, v in stats.items()
        }
        if tensors["obs_mean"].shape != tensors["obs_std"].shape:
            raise ValueError(
                f"obs_std must have shape {tuple(tensors['obs_mean'].shape)} (like obs_mean), "
                f"got {tuple(tensors['obs_std'].shape)}"
            )
        for name in ("target_mean", "target_std"):
            if tensors[name].ndim != 1:
                raise ValueError(
                    f"{name} must have shape (output_dim,), got {tuple(tensors[name].shape)}"
                )
        if tensors["target_mean"].shape != tensors["target_std"].shape:
            raise ValueError(
                f"target_std must have shape {tuple(tensors['target_mean'].shape)}, "
                f"got {tuple(tensors['target_std'].shape)}"
            )
        for name in ("obs_std", "target_std"):
            if not bool((tensors[name] > 0).all()):
                raise ValueError(f"{name} must be strictly positive")
        self.core = core
        for name, value in tensors.items():
            self.register_buffer(name, value)

    @property
    def input_shape(self) -> tuple[int, ...]:
        """Shape of one raw input sample (``obs_mean.shape``)."""
        return tuple(self.obs_mean.shape)

    @property
    def output_dim(self) -> int:
        """Dimension of the predicted mean."""
        return int(self.target_mean.shape[0])

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Predict raw-unit mean and log-variance from raw observations.

        Args:
            x: Raw observations of shape ``(batch, *obs_shape)``.

        Returns:
            ``(mean, log_var)``, each of shape ``(batch, output_dim)``.

        Raises:
            ValueError: If ``x`` does not have shape ``(batch, *obs_shape)``.
        """
        if x.ndim != self.obs_mean.ndim + 1 or tuple(x.shape[1:]) != self.input_shape:
            raise ValueError(
                f"x must have shape (batch, {', '.join(map(str, self.input_shape))}), "
                f"got {tuple(x.shape)}"
            )
        mean_n, log_var_n = self.core((x - self.obs_mean) / self.obs_std)
        mean = mean_n * self.target_std + self.target_mean
        log_var = log_var_n + 2.0 * torch.log(self.target_std)
        return mean, log_var

    def regularization(self) -> torch.Tensor:
        """Regulariser of the wrapped network.

        Returns:
            0-d tensor.
        """
        return total_regularization(self.core)

    def dropout_probabilities(self) -> list[float]:
        """Drop probabilities of the wrapped network's dropout layers.

        Returns:
            One float per dropout layer.
        """
        return [layer.dropout_probability for layer in concrete_dropout_layers(self.core)]

    def set_regularizers(self, weight_regularizer: float, dropout_regularizer: float) -> None:
        """Forward to :func:`set_regularizers` on the core network.

        Args:
            weight_regularizer: ``l**2 / N``.
            dropout_regularizer: ``2 / N``.
        """
        set_regularizers(self.core, weight_regularizer, dropout_regularizer)

    def model_config(self) -> dict[str, Any]:
        """Plain-type description used by :func:`save_checkpoint`.

        Returns:
            Dictionary with the core's config and the statistics' shapes.
        """
        return {
            "type": "NormalizedPolicy",
            "core": _model_config_of(self.core),
            "obs_shape": list(self.input_shape),
            "output_dim": self.output_dim,
        }


# --------------------------------------------------------------------------
# Losses
# --------------------------------------------------------------------------


def _check_loss_shapes(mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor) -> None:
    if mean.ndim != 2:
        raise ValueError(f"mean must have shape (batch, output_dim), got {tuple(mean.shape)}")
    expected = tuple(mean.shape)
    if tuple(log_var.shape) != expected:
        raise ValueError(
            f"log_var must have shape {expected} (like mean), got {tuple(log_var.shape)}"
        )
    if tuple(target.shape) != expected:
        raise ValueError(
            f"target must have shape {expected} (like mean), got {tuple(target.shape)}"
        )


def heteroscedastic_loss(
    mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor
) -> torch.Tensor:
    """The paper's heteroscedastic regression loss.

    ``loss = mean_b sum_d [exp(-s_bd) (y_bd - mu_bd)^2 + s_bd]`` with ``s`` the
    log-variance. This equals ``2 * gaussian_nll - D * log(2 pi)``, i.e. twice
    the Gaussian NLL without its constant (hence ``dropout_regularizer = 2/N``).

    Args:
        mean: Predicted mean, shape ``(batch, output_dim)``.
        log_var: Predicted log-variance, same shape as ``mean``.
        target: Targets, same shape as ``mean``.

    Returns:
        0-d tensor.

    Raises:
        ValueError: If a shape is wrong (the message names the argument).
    """
    _check_loss_shapes(mean, log_var, target)
    per_elem = torch.exp(-log_var) * (target - mean).pow(2) + log_var
    return per_elem.sum(dim=1).mean()


def beta_heteroscedastic_loss(
    mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor, beta: float
) -> torch.Tensor:
    """The beta-NLL of Seitzer et al. (ICLR 2022) on the heteroscedastic loss.

    ``loss = mean_b sum_d sg(exp(beta s_bd)) [exp(-s_bd) (y_bd - mu_bd)^2 + s_bd]`` with
    ``sg`` a stop-gradient: ``beta = 0`` is :func:`heteroscedastic_loss`; ``beta = 1`` gives
    the mean the gradient of a squared error, so targets the network finds hard are not
    down-weighted by the variance it predicts for them.

    Args:
        mean: Predicted mean, shape ``(batch, output_dim)``.
        log_var: Predicted log-variance, same shape as ``mean``.
        target: Targets, same shape as ``mean``.
        beta: In ``[0, 1]``.

    Returns:
        0-d tensor.

    Raises:
        ValueError: If a shape is wrong or ``beta`` is outside ``[0, 1]``.
    """
    _check_loss_shapes(mean, log_var, target)
    if not 0.0 <= float(beta) <= 1.0:
        raise ValueError(f"beta must lie in [0, 1], got {beta!r}")
    weight = torch.exp(float(beta) * log_var.detach())
    per_elem = weight * (torch.exp(-log_var) * (target - mean).pow(2) + log_var)
    return per_elem.sum(dim=1).mean()


def faithful_heteroscedastic_loss(
    mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor
) -> torch.Tensor:
    """The faithful heteroscedastic loss of Stirn et al. (AISTATS 2023).

    ``loss = mean_b sum_d [(y_bd - mu_bd)^2 + exp(-s_bd) (y_bd - sg(mu_bd))^2 + s_bd]`` with
    ``sg`` a stop-gradient: the mean gets exactly a squared error's gradient, the
    log-variance exactly the heteroscedastic loss's (which punishes over-confidence
    exponentially, unlike beta-NLL's). Pair it with a network whose log-variance reads its
    features through a stop-gradient (``DropoutVGGConfig.faithful_variance``), so the
    variance's fit cannot reshape the features the mean is read from.

    Args:
        mean: Predicted mean, shape ``(batch, output_dim)``.
        log_var: Predicted log-variance, same shape as ``mean``.
        target: Targets, same shape as ``mean``.

    Returns:
        0-d tensor.

    Raises:
        ValueError: If a shape is wrong (the message names the argument).
    """
    _check_loss_shapes(mean, log_var, target)
    squared = (target - mean).pow(2)
    per_elem = squared + torch.exp(-log_var) * (target - mean.detach()).pow(2) + log_var
    return per_elem.sum(dim=1).mean()


def gaussian_nll(mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Gaussian negative log-likelihood in nats, summed over dims, mean over batch.

    ``mean_b sum_d 0.5 [exp(-s) (y - mu)^2 + s + log(2 pi)]``.

    Args:
        mean: Predicted mean, shape ``(batch, output_dim)``.
        log_var: Predicted log-variance, same shape as ``mean``.
        target: Targets, same shape as ``mean``.

    Returns:
        0-d tensor.

    Raises:
        ValueError: If a shape is wrong (the message names the argument).
    """
    _check_loss_shapes(mean, log_var, target)
    per_elem = 0.5 * (torch.exp(-log_var) * (target - mean).pow(2) + log_var + _LOG_2PI)
    return per_elem.sum(dim=1).mean()


# --------------------------------------------------------------------------
# Monte-Carlo prediction
# --------------------------------------------------------------------------


@dataclass
class MCPrediction:
    """Monte-Carlo dropout predictive moments, each of shape ``(batch, output_dim)``.

    Args:
        mean: Mean of the sampled means.
        epistemic: Population variance (ddof 0) of the sampled means.
        aleatoric: Mean of the sampled variances ``exp(log_var)``.
        total: ``epistemic + aleatoric``.
        state: For a two-part model with an intermediate state estimate
            (:class:`PerceptionControlPolicy`): the same moments of that estimate, from the
            same samples, in units of the perception's label standard deviation
            (``state_scale``), shape ``(batch, state features)``; ``None`` otherwise.
    """

    mean: torch.Tensor
    epistemic: torch.Tensor
    aleatoric: torch.Tensor
    total: torch.Tensor
    state: "MCPrediction | None" = None

    @staticmethod
    def concatenate(parts: Sequence["MCPrediction"]) -> "MCPrediction":
        """The predictions of consecutive batches, joined along the batch dimension."""
        if not parts:
            raise ValueError("MCPrediction.concatenate needs at least one part")
        states = [part.state for part in parts]
        if any(state is None for state in states) and not all(state is None for state in states):
            raise ValueError("MCPrediction.concatenate: either every part has a state or none")
        return MCPrediction(
            mean=torch.cat([part.mean for part in parts]),
            epistemic=torch.cat([part.epistemic for part in parts]),
            aleatoric=torch.cat([part.aleatoric for part in parts]),
            total=torch.cat([part.total for part in parts]),
            state=None if states[0] is None else MCPrediction.concatenate(states),
        )


def _prepare_mc_input(
    model: nn.Module, x: torch.Tensor | np.ndarray, num_samples: int
) -> tuple[torch.Tensor, int]:
    if (
        isinstance(num_samples, bool)
        or not isinstance(num_samples, numbers.Integral)
        or num_samples < 1
    ):
        raise ValueError(f"num_samples must be an int >= 1, got {num_samples!r}")
    num_samples = int(num_samples)
    if not isinstance(x, torch.Tensor):
        param = next(model.parameters(), None)
        dtype = param.dtype if param is not None else torch.float32
        device = param.device if param is not None else None
        x = torch.as_tensor(np.asarray(x), dtype=dtype, device=device)
    input_shape = getattr(model, "input_shape", None)
    if input_shape is not None:
        input_shape = tuple(input_shape)
        if x.ndim != len(input_shape) + 1 or tuple(x.shape[1:]) != input_shape:
            expected = ", ".join(["batch", *map(str, input_shape)])
            raise ValueError(f"x must have shape ({expected}), got {tuple(x.shape)}")
    elif x.ndim < 2:
        raise ValueError(f"x must have shape (batch, ...), got {tuple(x.shape)}")
    return x, num_samples


def _check_model_output(mean: torch.Tensor, log_var: torch.Tensor, batch: int) -> None:
    if mean.ndim != 2 or mean.shape[0] != batch or tuple(log_var.shape) != tuple(mean.shape):
        raise ValueError(
            f"model must return (mean, log_var) of shape ({batch}, output_dim), "
            f"got {tuple(mean.shape)} and {tuple(log_var.shape)}"
        )


def _moments(
    means: torch.Tensor,
    log_vars: torch.Tensor,
    state: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
) -> MCPrediction:
    """Moments over dim 0 (the samples); ``state`` is ``(means, log_vars, scale)`` of the
    intermediate state estimate, normalised by ``scale`` before its moments are taken."""
    mean = means.mean(dim=0)
    epistemic = means.var(dim=0, unbiased=False)
    aleatoric = torch.exp(log_vars).mean(dim=0)
    state_moments = None
    if state is not None:
        state_means, state_log_vars, scale = state
        state_moments = _moments(state_means / scale, state_log_vars - 2.0 * torch.log(scale))
    return MCPrediction(
        mean=mean,
        epistemic=epistemic,
        aleatoric=aleatoric,
        total=epistemic + aleatoric,
        state=state_moments,
    )


def _sampled_outputs(forward, x: torch.Tensor, batch: int) -> tuple:
    """``forward(x)`` as ``(mean, log_var, state)``: ``state`` is ``(mean, log_var)`` of the
    model's state estimate when ``forward`` returns four tensors, else ``None``."""
    outputs = forward(x)
    mean, log_var = outputs[0], outputs[1]
    _check_model_output(mean, log_var, batch)
    return mean, log_var, (tuple(outputs[2:4]) if len(outputs) == 4 else None)


def _forward_of(model: nn.Module):
    """The model's forward, with its state estimate when it has one."""
    return getattr(model, "forward_with_state", model)


@contextmanager
def _mc_mode(model: nn.Module, force_sampling: bool) -> Iterator[None]:
    was_training = model.training
    if was_training:  # eval()/train() walk every module: skip them when already in eval mode
        model.eval()  # e.g. batch norm uses running statistics; dropout is governed by `sample`
    try:
        if force_sampling:
            with dropout_sampling(model, True), torch.inference_mode():
                yield
        else:
            with torch.inference_mode():
                yield
    finally:
        if was_training:
            model.train()


def mc_predict(
    model: nn.Module,
    x: torch.Tensor | np.ndarray,
    num_samples: int,
    *,
    force_sampling: bool = True,
) -> MCPrediction:
    """Monte-Carlo dropout prediction in ONE batched forward pass.

    The batch is repeated ``num_samples`` times along dim 0 (sample-major,
    shape ``(K*B, ...)``), passed through the model once, and the outputs are
    reshaped to ``(K, B, D)``. Runs under ``torch.inference_mode()`` with the
    model in eval mode (restored afterwards) and, by default, dropout sampling
    forced on in every concrete dropout layer (restored afterwards). Works for
    any model mapping ``(batch, ...)`` to ``(mean, log_var)`` of shape ``(batch, D)``.

    Args:
        model: The network (e.g. :class:`BayesianMLP`, :class:`NormalizedPolicy`).
        x: Inputs of shape ``(batch, ...)``; checked against ``model.input_shape``
            if the model defines it. Arrays are converted to the model's dtype.
        num_samples: Number of dropout samples ``K >= 1``.
        force_sampling: If false, the layers' own ``sample`` flags are used
            (deterministic models then give zero epistemic variance).

    Returns:
        :class:`MCPrediction`; ``epistemic`` is the population variance
        (ddof 0) over the ``K`` sampled means, so ``K = 1`` gives zeros.

    Raises:
        ValueError: If ``num_samples < 1`` or ``x``/the outputs have wrong shapes.
    """
    x, num_samples = _prepare_mc_input(model, x, num_samples)
    batch = x.shape[0]
    with _mc_mode(model, force_sampling):
        repeated = x.repeat(num_samples, *([1] * (x.ndim - 1)))
        mean, log_var, state = _sampled_outputs(_forward_of(model), repeated, num_samples * batch)
        return _moments(*_by_sample(num_samples, batch, mean, log_var, state, model))


def _by_sample(
    num_samples: int, batch: int, mean, log_var, state, model: nn.Module
) -> tuple[torch.Tensor, torch.Tensor, tuple | None]:
    """Sample-major outputs reshaped to ``(K, batch, dim)``, the state's with its scale."""

    def split(tensor: torch.Tensor) -> torch.Tensor:
        return tensor.reshape(num_samples, batch, -1)

    if state is None:
        return split(mean), split(log_var), None
    return split(mean), split(log_var), (split(state[0]), split(state[1]), model.state_scale)


def mc_predict_sequential(
    model: nn.Module,
    x: torch.Tensor | np.ndarray,
    num_samples: int,
    *,
    force_sampling: bool = True,
) -> MCPrediction:
    """Monte-Carlo dropout prediction with ``num_samples`` separate forward passes.

    Same semantics and return value as :func:`mc_predict` (it is the baseline
    of the batched-vs-sequential benchmark); the two agree in distribution.

    Args:
        model: The network.
        x: Inputs of shape ``(batch, ...)``.
        num_samples: Number of dropout samples ``K >= 1``.
        force_sampling: See :func:`mc_predict`.

    Returns:
        :class:`MCPrediction`.

    Raises:
        ValueError: If ``num_samples < 1`` or ``x``/the outputs have wrong shapes.
    """
    x, num_samples = _prepare_mc_input(model, x, num_samples)
    batch = x.shape[0]
    with _mc_mode(model, force_sampling):
        samples = [_sampled_outputs(_forward_of(model), x, batch) for _ in range(num_samples)]
        # Joined sample-major, the layout of mc_predict's one batched pass.
        mean, log_var = (torch.cat([sample[i] for sample in samples]) for i in (0, 1))
        state = None
        if samples[0][2] is not None:
            state = tuple(torch.cat([sample[2][i] for sample in samples]) for i in (0, 1))
        return _moments(*_by_sample(num_samples, batch, mean, log_var, state, model))


# --------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------


@dataclass
class TrainingConfig:
    """Hyper-parameters of :func:`train_bayesian_policy`.

    Args:
        validation_fraction: Fraction of samples held out for early stopping.
        batch_size: Minibatch size.
        max_epochs: Upper bound on training epochs.
        learning_rate: Adam learning rate.
        patience: Stop after this many epochs without a new best validation NLL.
        length_scale: Prior length-scale ``l``; ``weight_regularizer = l**2 / N``.
        eval_batch_size: Chunk size for validation forward passes.
        observation_normalization: ``"per_feature"``: each input feature by its own training
            mean/std (state vectors); ``"global"``: one mean/std over all features (images:
            a pixel that never changed in training must not be divided by a tiny std).
        learning_rate_schedule: ``"constant"``: Adam at ``learning_rate`` throughout;
            ``"cosine"``: annealed from ``learning_rate`` towards 0 over ``max_epochs``, per
            minibatch (``torch.optim.lr_scheduler.CosineAnnealingLR``). Annealing lets noisy
            minibatch gradients (small batches, dropout masks, heteroscedastic weights) settle
            instead of the weights wandering around the optimum. ``"one_cycle"``: Smith's
            one-cycle policy (``torch.optim.lr_scheduler.OneCycleLR`` with its defaults:
            ``learning_rate`` is the peak, reached after 30 % of the steps from a 25x lower
            start, then annealed far below the start; Adam's beta1 cycles 0.95 -> 0.85 ->
            0.95). It fits image regressors to fine detail better than cosine (measured on
            the cart-pole perception: thetadot near upright R^2 0.73 vs 0.50).
        snapshot_interval: Keep a copy of the weights every this many epochs in
            ``TrainingResult.snapshots`` (0: none), for a selection by another criterion than
            the validation NLL (e.g. closed-loop success).
        nll_beta: 0: the paper's heteroscedastic loss. ``beta`` in ``(0, 1]``: the beta-NLL of
            Seitzer et al. (ICLR 2022), each sample's term weighted by its own predicted
            variance to the power ``beta``, held constant in the gradient
            (:func:`beta_heteroscedastic_loss`). The plain loss lets a network give up on
            hard targets by predicting a large variance for them; with ``beta = 1`` the mean
            gets the gradient of a squared error while the variance is still learned.
        loss: ``"heteroscedastic"``: the paper's loss (or beta-NLL, see ``nll_beta``);
            ``"faithful"``: :func:`faithful_heteroscedastic_loss` (``nll_beta`` must be 0),
            for a network whose variance reads its features through a stop-gradient.
    """

    validation_fraction: float = 0.2  # standard 80/20 split; enough held-out data for a stable NLL
    batch_size: int = (
        256  # large enough for a smooth NLL gradient, small enough for many steps/epoch
    )
    max_epochs: int = 300  # MLP on expert rollouts converges well before this; a safety cap
    learning_rate: float = 1e-3  # Adam's default, robust for small MLPs on normalised data
    patience: int = 20  # tolerates validation-NLL noise from dropout while stopping overfitting
    length_scale: float = 1e-4  # Gal's reference prior length-scale (wr = l^2/N: very weak decay)
    eval_batch_size: int = 4096  # validation in few chunks; bounds memory for large data sets
    observation_normalization: str = "per_feature"  # state vectors; "global" for images
    learning_rate_schedule: str = "constant"  # "cosine"/"one_cycle" anneal over max_epochs
    snapshot_interval: int = 0  # no snapshots: the best validation NLL is returned
    nll_beta: float = 0.0  # the paper's loss
    loss: str = "heteroscedastic"  # the paper's loss

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming the first bad field (also run by the trainer, since
        ``yaml_load_typed`` sets fields after construction)."""
        if not (0.0 < self.validation_fraction < 1.0):
            raise ValueError(
                f"validation_fraction must be in (0, 1), got {self.validation_fraction!r}"
            )
        _check_positive_int("batch_size", self.batch_size)
        _check_positive_int("max_epochs", self.max_epochs)
        _check_positive_int("patience", self.patience)
        _check_positive_int("eval_batch_size", self.eval_batch_size)
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate!r}")
        if not (math.isfinite(self.length_scale) and self.length_scale > 0):
            raise ValueError(f"length_scale must be > 0, got {self.length_scale!r}")
        if self.observation_normalization not in ("per_feature", "global"):
            raise ValueError(
                "observation_normalization must be 'per_feature' or 'global', "
                f"got {self.observation_normalization!r}"
            )
        if int(self.snapshot_interval) != self.snapshot_interval or self.snapshot_interval < 0:
            raise ValueError(
                f"snapshot_interval must be an integer >= 0, got {self.snapshot_interval!r}"
            )
        if self.learning_rate_schedule not in ("constant", "cosine", "one_cycle"):
            raise ValueError(
                "learning_rate_schedule must be 'constant', 'cosine' or 'one_cycle', "
                f"got {self.learning_rate_schedule!r}"
            )
        if not (isinstance(self.nll_beta, (int, float)) and 0.0 <= self.nll_beta <= 1.0):
            raise ValueError(f"nll_beta must lie in [0, 1], got {self.nll_beta!r}")
        if self.loss not in ("heteroscedastic", "faithful"):
            raise ValueError(f"loss must be 'heteroscedastic' or 'faithful', got {self.loss!r}")
        if self.loss == "faithful" and self.nll_beta != 0:
            raise ValueError(f"nll_beta must be 0 with loss 'faithful', got {self.nll_beta!r}")


@dataclass
class TrainingHistory:
    """Per-epoch training record (index ``i`` is epoch ``epoch[i]``, 1-based).

    Args:
        epoch: Epoch numbers.
        train_loss: Mean over minibatches of heteroscedastic loss + regulariser
            (normalised units).
        train_nll: Mean over minibatches of the data term alone: the heteroscedastic loss (or
            beta-NLL), or with ``loss = "faithful"`` the faithful loss (squared error + NLL).
        val_nll: Validation Gaussian NLL (nats, raw units, dropout off).
        dropout_probabilities: Drop probability of each layer after the epoch.
        learning_rate: Adam's learning rate at the end of the epoch (see
            ``TrainingConfig.learning_rate_schedule``).
    """

    epoch: list[int] = field(default_factory=list)
    train_loss: list[float] = field(default_factory=list)
    train_nll: list[float] = field(default_factory=list)
    val_nll: list[float] = field(default_factory=list)
    dropout_probabilities: list[list[float]] = field(default_factory=list)
    learning_rate: list[float] = field(default_factory=list)

    def to_dict(self) -> dict[str, list]:
        """Plain-type copy (suitable for a checkpoint's ``extra``).

        Returns:
            Dictionary of lists.
        """
        return copy.deepcopy(asdict(self))


@dataclass
class TrainingResult:
    """Outcome of :func:`train_bayesian_policy`.

    Args:
        model: Trained policy mapping raw observations to raw-unit ``(mean, log_var)``,
            holding the best-validation weights.
        history: Per-epoch record.
        best_epoch: 1-based epoch with the lowest validation NLL.
        epochs_run: Number of epochs trained.
        stopped_early: Whether patience ended training before ``max_epochs``.
        dropout_probabilities: Drop probabilities of the returned model.
        val_nll: Validation NLL of the returned model (nats, raw units).
        num_train: Training-set size ``N`` used for the regularisers.
        num_val: Validation-set size.
        train_indices: Row indices of the training split.
        val_indices: Row indices of the validation split.
        snapshots: Epoch -> the core's weights (``state_dict`` copies) after that epoch, every
            ``TrainingConfig.snapshot_interval`` epochs; load one with
            :meth:`TrainingResult.policy_at`.
    """

    model: NormalizedPolicy
    history: TrainingHistory
    best_epoch: int
    epochs_run: int
    stopped_early: bool
    dropout_probabilities: list[float]
    val_nll: float
    num_train: int
    num_val: int
    train_indices: np.ndarray
    val_indices: np.ndarray
    snapshots: dict[int, dict[str, torch.Tensor]] = field(default_factory=dict)

    def policy_at(self, epoch: int) -> NormalizedPolicy:
        """A copy of ``model`` holding the weights snapshotted after ``epoch`` (eval mode)."""
        if epoch not in self.snapshots:
            raise ValueError(f"no snapshot of epoch {epoch}; have {sorted(self.snapshots)}")
        policy = copy.deepcopy(self.model)
        policy.core.load_state_dict(self.snapshots[epoch])
        policy.eval()
        return policy


ModelSpec = nn.Module | BayesianMLPConfig | Callable[[float, float], nn.Module]


def _build_core(
    spec: ModelSpec, weight_regularizer: float, dropout_regularizer: float
) -> nn.Module:
    if isinstance(spec, nn.Module):
        core = spec
        set_regularizers(core, weight_regularizer, dropout_regularizer)
    elif isinstance(spec, BayesianMLPConfig):
        core = BayesianMLP(
            config=replace(
                spec,
                weight_regularizer=weight_regularizer,
                dropout_regularizer=dropout_regularizer,
            )
        )
    elif callable(spec):
        core = spec(weight_regularizer, dropout_regularizer)
        if not isinstance(core, nn.Module):
            raise TypeError(f"model factory must return an nn.Module, got {type(core).__name__}")
        set_regularizers(core, weight_regularizer, dropout_regularizer)
    else:
        raise TypeError(
            "model must be an nn.Module, a BayesianMLPConfig or a factory "
            f"(weight_regularizer, dropout_regularizer) -> nn.Module; got {type(spec).__name__}"
        )
    if not concrete_dropout_layers(core):
        raise ValueError("model has no ConcreteDropout layers")
    return core


def _std_floor(std: np.ndarray) -> np.ndarray:
    return np.where(std > 1e-8, std, 1.0)


def _evaluate_nll(policy: nn.Module, obs: torch.Tensor, tgt: torch.Tensor, chunk: int) -> float:
    total = 0.0
    with dropout_sampling(policy, False), torch.inference_mode():
        for start in range(0, obs.shape[0], chunk):
            mean, log_var = policy(obs[start : start + chunk])
            n = mean.shape[0]
            total += float(gaussian_nll(mean, log_var, tgt[start : start + chunk])) * n
    return total / obs.shape[0]


def train_bayesian_policy(
    model: ModelSpec,
    observations: np.ndarray,
    targets: np.ndarray,
    config: TrainingConfig,
    seed: int,
    progress: bool = True,
) -> TrainingResult:
    """Train a concrete-dropout heteroscedastic policy by imitation.

    Steps: a seeded random train/validation split; observation and target
    mean/std from the *training* split (std floored to 1 where ~0); the
    regularisers set from the training-set size ``N`` (``wr = l**2 / N``,
    ``dr = 2 / N``); Adam on ``heteroscedastic_loss + regularization`` in
    normalised units; after each epoch the validation Gaussian NLL in raw
    units with dropout sampling off; early stopping with ``patience`` and
    restoration of the best weights. The result wraps the network in a
    :class:`NormalizedPolicy`. All randomness (init, split, shuffling, masks)
    derives from ``seed``; the caller's global torch RNG state is preserved.

    Args:
        model: A network in normalised units (trained in place; its regularisers
            are overwritten), a :class:`BayesianMLPConfig`, a factory
            ``(weight_regularizer, dropout_regularizer) -> nn.Module``, or a trained
            :class:`NormalizedPolicy` to fine-tune: its core is trained in place and
            its observation and target scaling are kept (new statistics would shift
            what the trained weights see and predict).
        observations: Array of shape ``(num_samples, obs_dim)``.
        targets: Array of shape ``(num_samples, output_dim)``.
        config: Training hyper-parameters.
        seed: Seed for all randomness.
        progress: Show a tqdm progress bar over epochs.

    Returns:
        :class:`TrainingResult`.

    Raises:
        ValueError: On wrong shapes, non-finite data, too few samples, or a model
            whose output does not match the targets.
        FloatingPointError: If the training loss or validation NLL becomes non-finite.
    """
    obs_np = np.asarray(observations)
    if obs_np.dtype != np.float32:  # float32 (images) stays float32: it bounds the memory
        obs_np = obs_np.astype(np.float64)
    tgt_np = np.asarray(targets, dtype=np.float64)
    if obs_np.ndim < 2:
        raise ValueError(
            f"observations must have shape (num_samples, *obs_shape), got {obs_np.shape}"
        )
    if tgt_np.ndim != 2 or tgt_np.shape[0] != obs_np.shape[0]:
        raise ValueError(
            f"targets must have shape ({obs_np.shape[0]}, output_dim), got {tgt_np.shape}"
        )
    if not (np.isfinite(obs_np).all() and np.isfinite(tgt_np).all()):
        raise ValueError("observations and targets must be finite")
    n_total = obs_np.shape[0]
    config.validate()
    n_val = int(round(config.validation_fraction * n_total))
    n_train = n_total - n_val
    if n_val < 1 or n_train < 2:
        raise ValueError(f"need at least 2 training and 1 validation sample, got {n_total} samples")

    rng = np.random.default_rng(seed)
    perm = rng.permutation(n_total)
    train_idx, val_idx = perm[:n_train], perm[n_train:]
    obs_train = obs_np[train_idx]
    fine_tune = isinstance(model, NormalizedPolicy)
    if fine_tune:
        if tuple(model.input_shape) != tuple(obs_np.shape[1:]):
            raise ValueError(
                f"observations have shape {obs_np.shape[1:]} per sample, the policy to "
                f"fine-tune expects {tuple(model.input_shape)}"
            )
        obs_mean = model.obs_mean.detach().cpu().numpy().astype(np.float64)
        obs_std = model.obs_std.detach().cpu().numpy().astype(np.float64)
        tgt_mean = model.target_mean.detach().cpu().numpy().astype(np.float64)
        tgt_std = model.target_std.detach().cpu().numpy().astype(np.float64)
        model = model.core
    elif config.observation_normalization == "global":
        obs_mean = np.full(obs_np.shape[1:], obs_train.mean(dtype=np.float64))
        obs_std = np.full(obs_np.shape[1:], float(_std_floor(obs_train.std(dtype=np.float64))))
    else:
        obs_mean = obs_train.mean(axis=0, dtype=np.float64)
        obs_std = _std_floor(obs_train.std(axis=0, dtype=np.float64))
    if not fine_tune:
        tgt_mean = tgt_np[train_idx].mean(axis=0)
        tgt_std = _std_floor(tgt_np[train_idx].std(axis=0))

    weight_reg = config.length_scale**2 / n_train
    dropout_reg = 2.0 / n_train

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        core = _build_core(model, weight_reg, dropout_reg)
        param = next(core.parameters())
        device, dtype = param.device, param.dtype
        policy = NormalizedPolicy(core, obs_mean, obs_std, tgt_mean, tgt_std).to(device)

        def as_t(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(a, dtype=dtype, device=device)

        x_train = as_t((obs_train - obs_mean.astype(obs_np.dtype)) / obs_std.astype(obs_np.dtype))
        del obs_train
        y_train = as_t((tgt_np[train_idx] - tgt_mean) / tgt_std)
        x_val_raw = as_t(obs_np[val_idx])
        y_val_raw = as_t(tgt_np[val_idx])

        with torch.no_grad():
            probe_mean, probe_log_var = core(x_train[:1])
        if (
            tuple(probe_mean.shape) != (1, tgt_np.shape[1])
            or probe_log_var.shape != probe_mean.shape
        ):
            raise ValueError(
                f"model outputs mean of shape {tuple(probe_mean.shape[1:])} per sample, "
                f"targets have shape ({tgt_np.shape[1]},)"
            )

        generator = torch.Generator(device="cpu").manual_seed(seed)
        optimizer = torch.optim.Adam(core.parameters(), lr=config.learning_rate)
        scheduler = None
        total_steps = config.max_epochs * -(-n_train // config.batch_size)
        if config.learning_rate_schedule == "cosine":
            scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=total_steps)
        elif config.learning_rate_schedule == "one_cycle":
            scheduler = torch.optim.lr_scheduler.OneCycleLR(
                optimizer, max_lr=config.learning_rate, total_steps=total_steps
            )
        history = TrainingHistory()
        best_nll = math.inf
        best_state: dict[str, torch.Tensor] | None = None
        snapshots: dict[int, dict[str, torch.Tensor]] = {}
        best_epoch = 0
        stopped_early = False
        epoch = 0

        core.train()
        set_dropout_sampling(core, True)
        bar = tqdm(range(1, config.max_epochs + 1), disable=not progress, desc="train policy")
        for epoch in bar:
            order = torch.randperm(n_train, generator=generator).to(device)
            loss_sum = nll_sum = 0.0
            n_batches = 0
            for start in range(0, n_train, config.batch_size):
                idx = order[start : start + config.batch_size]
                mean, log_var = core(x_train[idx])
                if config.loss == "faithful":
                    nll = faithful_heteroscedastic_loss(mean, log_var, y_train[idx])
                elif config.nll_beta > 0:
                    nll = beta_heteroscedastic_loss(mean, log_var, y_train[idx], config.nll_beta)
                else:
                    nll = heteroscedastic_loss(mean, log_var, y_train[idx])
                loss = nll + total_regularization(core).to(nll.device)
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"non-finite training loss at epoch {epoch}")
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                if scheduler is not None:
                    scheduler.step()
                loss_sum += float(loss.detach())
                nll_sum += float(nll.detach())
                n_batches += 1
            val_nll = _evaluate_nll(policy, x_val_raw, y_val_raw, config.eval_batch_size)
            if not math.isfinite(val_nll):
                raise FloatingPointError(f"non-finite validation NLL at epoch {epoch}")
            set_dropout_sampling(core, True)
            history.epoch.append(epoch)
            history.train_loss.append(loss_sum / n_batches)
            history.train_nll.append(nll_sum / n_batches)
            history.val_nll.append(val_nll)
            history.dropout_probabilities.append(
                [layer.dropout_probability for layer in concrete_dropout_layers(core)]
            )
            history.learning_rate.append(float(optimizer.param_groups[0]["lr"]))
            if config.snapshot_interval and epoch % config.snapshot_interval == 0:
                snapshots[epoch] = {k: v.detach().clone() for k, v in core.state_dict().items()}
            if val_nll < best_nll:
                best_nll, best_epoch = val_nll, epoch
                best_state = {k: v.detach().clone() for k, v in core.state_dict().items()}
            bar.set_postfix(val_nll=f"{val_nll:.4f}", best=best_epoch)
            if epoch - best_epoch >= config.patience:
                stopped_early = epoch < config.max_epochs
                break
        bar.close()

    if best_state is not None:
        core.load_state_dict(best_state)
    core.eval()
    policy.eval()
    return TrainingResult(
        model=policy,
        history=history,
        best_epoch=best_epoch,
        epochs_run=epoch,
        stopped_early=stopped_early,
        dropout_probabilities=policy.dropout_probabilities(),
        val_nll=best_nll,
        num_train=n_train,
        num_val=n_val,
        train_indices=train_idx,
        val_indices=val_idx,
        snapshots=snapshots,
    )


# --------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------

CHECKPOINT_FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint could not be written or read (the message names path and problem)."""


def _model_config_of(model: nn.Module) -> dict[str, Any]:
    method = getattr(model, "model_config", None)
    if not callable(method):
        raise CheckpointError(
            f"{type(model).__name__} is not checkpointable: it has no model_config() method"
        )
    config = method()
    if not isinstance(config, dict) or not isinstance(config.get("type"), str):
        raise CheckpointError(
            f"{type(model).__name__}.model_config() must return a dict with a 'type' string"
        )
    return config


def _build_bayesian_mlp(config: Mapping[str, Any]) -> nn.Module:
    return BayesianMLP(config=BayesianMLPConfig.from_dict(config["config"]))


def _build_normalized_policy(config: Mapping[str, Any]) -> nn.Module:
    core = build_model_from_config(config["core"])
    obs_shape = tuple(int(s) for s in config["obs_shape"])
    output_dim = int(config["output_dim"])
    return NormalizedPolicy(
        core,
        torch.zeros(obs_shape),
        torch.ones(obs_shape),
        torch.zeros(output_dim),
        torch.ones(output_dim),
    )


_MODEL_BUILDERS: dict[str, Callable[[Mapping[str, Any]], nn.Module]] = {
    "BayesianMLP": _build_bayesian_mlp,
    "NormalizedPolicy": _build_normalized_policy,
}


def register_model_type(name: str, builder: Callable[[Mapping[str, Any]], nn.Module]) -> None:
    """Make another model type loadable by :func:`load_checkpoint`.

    The model must have ``model_config()`` returning a plain-type dict with
    ``"type": name``; ``builder(config)`` must rebuild it (weights are loaded
    afterwards).

    Args:
        name: The ``"type"`` value.
        builder: Function from the config dict to a freshly initialised model.
    """
    _MODEL_BUILDERS[name] = builder


def build_model_from_config(config: Mapping[str, Any]) -> nn.Module:
    """Rebuild a (randomly initialised) model from its ``model_config()`` dict.

    Args:
        config: Dictionary with a registered ``"type"``.

    Returns:
        The model.

    Raises:
        ValueError: If the type is unknown or the config is invalid.
    """
    if not isinstance(config, Mapping):
        raise ValueError(f"model config must be a dict, got {type(config).__name__}")
    model_type = config.get("type")
    builder = _MODEL_BUILDERS.get(model_type)  # type: ignore[arg-type]
    if builder is None:
        raise ValueError(f"unknown model type {model_type!r}; known: {sorted(_MODEL_BUILDERS)}")
    try:
        return builder(config)
    except (KeyError, TypeError) as exc:
        raise ValueError(f"invalid {model_type} config: {exc!r}") from exc


def _fsync_directory(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def save_checkpoint(
    path: str | os.PathLike[str],
    model: nn.Module,
    extra: dict[str, Any] | None = None,
) -> None:
    """Atomically write ``model`` (config + weights) and ``extra`` to ``path``.

    The payload ``{'format_version', 'model_config', 'state_dict', 'extra'}``
    is written to a temporary file in the same directory, flushed, fsynced,
    re-read with ``torch.load(weights_only=True)`` (so an unloadable ``extra``
    is caught now) and moved into place with ``os.replace``. On any failure
    the temporary file is removed and an existing file at ``path`` is left
    untouched. ``extra`` may hold only ``weights_only``-loadable values
    (``int``, ``float``, ``str``, ``bool``, ``None``, lists/tuples/dicts, tensors).

    Args:
        path: Destination file.
        model: Model with ``model_config()`` (e.g. :class:`BayesianMLP`,
            :class:`NormalizedPolicy`).
        extra: Additional metadata (default ``{}``).

    Raises:
        CheckpointError: If the model is not checkpointable or writing fails.
    """
    path = Path(path)
    if extra is not None and not isinstance(extra, dict):
        raise CheckpointError(f"extra for checkpoint {path} must be a dict or None")
    payload = {
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "model_config": _model_config_of(model),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "extra": {} if extra is None else extra,
    }
    directory = path.parent
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    except OSError as exc:
        raise CheckpointError(f"cannot write checkpoint {path}: {exc}") from exc
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(payload, fh)
            fh.flush()
            os.fsync(fh.fileno())
        torch.load(tmp, map_location="cpu", weights_only=True)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, Exception):
            raise CheckpointError(
                f"cannot write checkpoint {path}: {type(exc).__name__}: {exc}"
            ) from exc
        raise
    _fsync_directory(directory)


def _short(exc: BaseException, limit: int = 300) -> str:
    text = f"{type(exc).__name__}: {exc}"
    return text if len(text) <= limit else text[:limit] + "..."


def load_checkpoint(
    path: str | os.PathLike[str], *, map_location: str | torch.device = "cpu"
) -> tuple[nn.Module, dict[str, Any]]:
    """Load a checkpoint written by :func:`save_checkpoint`.

    Uses ``torch.load(path, weights_only=True)``, rebuilds the model from the
    stored config and loads the weights strictly. The model is returned in
    eval mode with dropout sampling on (the layers' default).

    Args:
        path: Checkpoint file.
        map_location: Device for the loaded tensors.

    Returns:
        ``(model, extra)``.

    Raises:
        CheckpointError: If the file is missing, corrupt, of another format
            version, has an invalid config, or its ``state_dict`` does not match
            the config (missing/unexpected keys, shape mismatches).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist or is not a file")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:
        raise CheckpointError(
            f"checkpoint {path} is corrupt or unreadable ({_short(exc)})"
        ) from exc
    if not isinstance(payload, dict):
        raise CheckpointError(f"checkpoint {path} does not contain a checkpoint dict")
    missing = {"format_version", "model_config", "state_dict", "extra"} - set(payload)
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks entries {sorted(missing)}")
    version = payload["format_version"]
    if version != CHECKPOINT_FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format_version {version!r}, "
            f"expected {CHECKPOINT_FORMAT_VERSION}"
        )
    state_dict, extra = payload["state_dict"], payload["extra"]
    if not isinstance(state_dict, dict) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state_dict.items()
    ):
        raise CheckpointError(f"checkpoint {path}: state_dict must map names to tensors")
    if not isinstance(extra, dict):
        raise CheckpointError(f"checkpoint {path}: extra must be a dict")
    try:
        model = build_model_from_config(payload["model_config"])
    except ValueError as exc:
        raise CheckpointError(f"checkpoint {path} has an invalid model_config: {exc}") from exc

    expected = model.state_dict()
    problems = []
    missing_keys = sorted(set(expected) - set(state_dict))
    unexpected_keys = sorted(set(state_dict) - set(expected))
    if missing_keys:
        problems.append(f"missing keys {missing_keys}")
    if unexpected_keys:
        problems.append(f"unexpected keys {unexpected_keys}")
    mismatched = [
        f"{k}: stored {tuple(state_dict[k].shape)} vs config {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state_dict and tuple(state_dict[k].shape) != tuple(v.shape)
    ]
    if mismatched:
        problems.append("shape mismatch " + "; ".join(mismatched))
    if problems:
        raise CheckpointError(
            f"checkpoint {path}: state_dict does not match model_config: " + ", ".join(problems)
        )
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint {path}: cannot load state_dict ({_short(exc)})") from exc
    model.to(map_location)
    model.eval()
    return model, extra


# --------------------------------------------------------------------------
# DropoutVGG (vision) and the fast sampling scheme
# --------------------------------------------------------------------------


@dataclass
class DropoutVGGConfig:
    """Architecture of :class:`DropoutVGG` (plain types, so checkpoints load weights-only).

    Args:
        input_shape: ``(channels, height, width)`` of one observation (e.g. stacked frames).
        output_dim: Dimension of the predicted mean.
        channels: Output channels of each VGG block.
        convs_per_block: 3x3 convolutions per block (VGG uses 2-3).
        hidden: Width of the dense layer of the head.
        weight_regularizer: ``l**2 / N`` for every dropout layer.
        dropout_regularizer: ``2 / N`` for every dropout layer.
        init_dropout_p: Initial drop probability of every dropout layer.
        input_dropout: ``True``: spatial dropout in front of the first convolution too (Gal's
            layout: every weight layer). ``False``: the first convolution sees every input
            channel. For a frame stack an input channel is a whole frame, and dropping one
            hides the motion between frames, which is how velocities are read.
        faithful_variance: ``True``: the log-variance rows of the output layer read the
            hidden features through a stop-gradient (the same dropout mask), so fitting the
            variance cannot reshape the features the mean is read from ("faithful"
            heteroscedastic regression, Stirn et al., AISTATS 2023). With
            ``TrainingConfig.loss = "faithful"`` the trunk then learns exactly as under a
            squared error. Measured on the cart-pole perception (thetadot from a frame stack, R^2 on
            held-out frames): a squared error 0.86, the joint heteroscedastic loss 0.63
            (beta = 0) and 0.66 (beta = 1).
    """

    input_shape: tuple[int, ...] = (3, 32, 64)
    output_dim: int = 1
    channels: tuple[int, ...] = (16, 32, 64)
    convs_per_block: int = 2
    hidden: int = 128
    weight_regularizer: float = 1e-6
    dropout_regularizer: float = 1e-5
    init_dropout_p: float = 0.1
    input_dropout: bool = True
    faithful_variance: bool = False  # the paper's split output layer, trained jointly

    def __post_init__(self) -> None:
        self.input_shape = tuple(int(s) for s in self.input_shape)
        self.channels = tuple(int(c) for c in self.channels)
        if len(self.input_shape) != 3 or min(self.input_shape) < 1:
            raise ValueError(
                f"input_shape must be (channels, height, width), got {self.input_shape}"
            )
        _check_positive_int("output_dim", self.output_dim)
        _check_positive_int("convs_per_block", self.convs_per_block)
        _check_positive_int("hidden", self.hidden)
        for width in self.channels:
            _check_positive_int("channels entries", width)
        pooled = 2 ** len(self.channels)
        if self.input_shape[1] % pooled or self.input_shape[2] % pooled:
            raise ValueError(
                f"input_shape height and width must be divisible by 2**len(channels) = {pooled}"
            )
        _check_probability("init_dropout_p", self.init_dropout_p)

    def to_dict(self) -> dict[str, Any]:
        """Plain-type dict."""
        data = asdict(self)
        data["input_shape"] = list(self.input_shape)
        data["channels"] = list(self.channels)
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "DropoutVGGConfig":
        """Inverse of :meth:`to_dict`."""
        return cls(**dict(data))


class DropoutVGG(nn.Module):
    """The paper's DropoutVGG: VGG blocks with spatial Concrete Dropout, a dropout dense head.

    Layout: per block ``[SCD(Conv3x3) -> ReLU] * convs_per_block -> MaxPool2`` (the first
    convolution without its dropout if ``input_dropout`` is False); then
    ``CD(Linear(flat, hidden)) -> ReLU -> CD(Linear(hidden, 2 * output_dim))``, the output split
    into mean and log-variance (the paper's split output layer). With ``faithful_variance`` the
    log-variance rows read the masked hidden features through a stop-gradient, so only the
    mean trains the trunk, the dense layer and the output layer's drop probability.
    ``features`` is the convolutional trunk and ``head`` the dense part, so the fast sampling
    scheme (:func:`mc_predict_head`) can run the trunk once.
    """

    def __init__(self, config: DropoutVGGConfig | None = None) -> None:
        super().__init__()
        self.config = DropoutVGGConfig() if config is None else config
        cfg = self.config
        regularizers = {
            "weight_regularizer": cfg.weight_regularizer,
            "dropout_regularizer": cfg.dropout_regularizer,
            "init_p": cfg.init_dropout_p,
        }
        layers: list[nn.Module] = []
        in_channels = cfg.input_shape[0]
        for out_channels in cfg.channels:
            for _ in range(cfg.convs_per_block):
                conv = nn.Conv2d(in_channels, out_channels, 3, padding=1)
                if layers or cfg.input_dropout:
                    layers.append(SpatialConcreteDropout(conv, **regularizers))
                else:
                    layers.append(conv)  # the input frames are never dropped
                layers.append(nn.ReLU())
                in_channels = out_channels
            layers.append(nn.MaxPool2d(2))
        self.trunk = nn.Sequential(*layers)
        pooled = 2 ** len(cfg.channels)
        flat = in_channels * (cfg.input_shape[1] // pooled) * (cfg.input_shape[2] // pooled)
        self.dense = ConcreteDropout(nn.Linear(flat, cfg.hidden), **regularizers)
        self.output = ConcreteDropout(nn.Linear(cfg.hidden, 2 * cfg.output_dim), **regularizers)

    @property
    def input_shape(self) -> tuple[int, ...]:
        """Shape of one input sample."""
        return tuple(self.config.input_shape)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The convolutional trunk, flattened: ``(batch, flat)``."""
        return self.trunk(x).flatten(1)

    def head(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The dense head: ``(mean, log_var)``."""
        hidden = torch.relu(self.dense(features))
        dim = self.config.output_dim
        if not self.config.faithful_variance:
            out = self.output(hidden)
            return out[:, :dim], out[:, dim:]
        if self.output.sample:  # one mask for both halves, as in the joint layer
            hidden = hidden * self.output.sample_mask(hidden)
        weight, bias = self.output.layer.weight, self.output.layer.bias
        mean = nn.functional.linear(hidden, weight[:dim], bias[:dim])
        log_var = nn.functional.linear(hidden.detach(), weight[dim:], bias[dim:])
        return mean, log_var

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, log_var)``, each ``(batch, output_dim)``."""
        return self.head(self.features(x))

    def regularization(self) -> torch.Tensor:
        """Sum of the dropout layers' regularisers."""
        return total_regularization(self)

    def dropout_probabilities(self) -> list[float]:
        """Drop probability per dropout layer (trunk first)."""
        return [layer.dropout_probability for layer in concrete_dropout_layers(self)]

    def model_config(self) -> dict[str, Any]:
        """Plain-type description used by :func:`save_checkpoint`."""
        return {"type": "DropoutVGG", "config": self.config.to_dict()}


def _build_dropout_vgg(config: Mapping[str, Any]) -> nn.Module:
    return DropoutVGG(DropoutVGGConfig.from_dict(config["config"]))


register_model_type("DropoutVGG", _build_dropout_vgg)


class PerceptionEnsemble(nn.Module):
    """A deep ensemble of MC-dropout perceptions; its posterior is the members' mixture.

    The members (e.g. :class:`NormalizedPolicy` around :class:`DropoutVGG`, trained from
    different seeds on the same data, as in Lakshminarayanan et al. 2017) share one
    architecture; each works in raw units with its own scaling (``target_std`` differs only by
    the seed's validation split), and the ensemble's ``target_std`` is member 0's. The
    ensemble is a Bayesian model whose approximate posterior is an equal mixture of the
    members' dropout posteriors, so one Monte-Carlo draw is a member *and* its dropout masks:

    * while any dropout layer samples (:func:`mc_predict`, :func:`mc_predict_head`), each
      row of the batch is one draw: rows are dealt to members in a balanced random order
      (each member gets ``rows / M`` of them, up to one; with ``mc_predict``'s sample-major
      repetition of one observation, ``K / M`` samples each) and pass through that member;
    * with sampling off, every member sees every row and the output is the mixture's moments
      (mean of the means; log of the mean variance plus the variance of the means).

    Measured in session 7 on the vision job's frames: the members' disagreement separated the
    ticks after a novel object appears from those before it with AUROC 0.97 (4 members),
    where one member's MC dropout variance scored 0.45: dropout barely reacts to the object,
    differently initialised members read it differently.

    Args:
        members: At least one perception, each with ``input_shape``, ``output_dim`` and
            ``target_std`` (its label scaling).
    """

    def __init__(self, members: Sequence[nn.Module]) -> None:
        super().__init__()
        members = list(members)
        if not members:
            raise ValueError("PerceptionEnsemble needs at least one member")
        first = members[0]
        for index, member in enumerate(members):
            for name in ("input_shape", "output_dim", "target_std"):
                if not hasattr(member, name):
                    raise ValueError(f"PerceptionEnsemble member {index} has no {name}")
            if tuple(member.input_shape) != tuple(first.input_shape):
                raise ValueError(
                    f"PerceptionEnsemble member {index} input_shape {tuple(member.input_shape)}"
                    f" differs from member 0's {tuple(first.input_shape)}"
                )
            if int(member.output_dim) != int(first.output_dim):
                raise ValueError(
                    f"PerceptionEnsemble member {index} predicts {int(member.output_dim)} "
                    f"features, member 0 {int(first.output_dim)}"
                )
        self.members = nn.ModuleList(members)

    @property
    def input_shape(self) -> tuple[int, ...]:
        """Shape of one raw observation."""
        return tuple(self.members[0].input_shape)

    @property
    def output_dim(self) -> int:
        """Dimension of the state estimate."""
        return int(self.members[0].output_dim)

    @property
    def target_std(self) -> torch.Tensor:
        """Member 0's label standard deviation (the unit of the state moments)."""
        return self.members[0].target_std

    def __len__(self) -> int:
        return len(self.members)

    def _sampling(self) -> bool:
        return any(layer.sample for layer in concrete_dropout_layers(self))

    def _deal(self, rows: int, device: torch.device) -> list[torch.Tensor]:
        """Row indices per member: a balanced assignment in random order (torch's RNG)."""
        owners = torch.arange(rows, device=device) % len(self.members)
        owners = owners[torch.randperm(rows, device=device)]
        return [torch.nonzero(owners == m).flatten() for m in range(len(self.members))]

    def _combine(self, run_member, inputs: Sequence[torch.Tensor], rows: int):
        """``run_member(m, *inputs)`` per member: dealt rows if sampling, else the mixture."""
        if not self._sampling():
            outputs = [run_member(m, *inputs) for m in range(len(self.members))]
            means = torch.stack([mean for mean, _ in outputs])
            variance = torch.stack([log_var.exp() for _, log_var in outputs]).mean(0)
            return means.mean(0), torch.log(variance + means.var(0, unbiased=False))
        mean = log_var = None
        for m, index in enumerate(self._deal(rows, inputs[0].device)):
            if index.numel() == 0:
                continue
            member_mean, member_log_var = run_member(m, *(t[index] for t in inputs))
            if mean is None:
                mean = member_mean.new_empty((rows, member_mean.shape[1]))
                log_var = member_log_var.new_empty((rows, member_log_var.shape[1]))
            mean[index], log_var[index] = member_mean, member_log_var
        return mean, log_var

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw ``(mean, log_var)`` of the state: one mixture draw per row, or its moments."""
        return self._combine(lambda m, rows: self.members[m](rows), (x,), x.shape[0])

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Every member's trunk features, side by side: ``(batch, M * features)``."""
        return torch.cat([_split_model(member)[0](x) for member in self.members], dim=1)

    def head(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The dense heads on :meth:`features`: each row through its dealt member's head."""
        if features.shape[1] % len(self.members):
            raise ValueError(
                f"features of width {features.shape[1]} are not {len(self.members)} members' "
                "equal trunk outputs"
            )
        width = features.shape[1] // len(self.members)

        def run_member(m: int, rows: torch.Tensor):
            return _split_model(self.members[m])[1](rows[:, m * width : (m + 1) * width])

        return self._combine(run_member, (features,), features.shape[0])

    def dropout_probabilities(self) -> list[float]:
        """Drop probability per dropout layer, member after member."""
        return [layer.dropout_probability for layer in concrete_dropout_layers(self)]

    def model_config(self) -> dict[str, Any]:
        """Plain-type description used by :func:`save_checkpoint`."""
        return {
            "type": "PerceptionEnsemble",
            "members": [_model_config_of(member) for member in self.members],
        }


def _build_perception_ensemble(config: Mapping[str, Any]) -> nn.Module:
    return PerceptionEnsemble([build_model_from_config(member) for member in config["members"]])


register_model_type("PerceptionEnsemble", _build_perception_ensemble)


class PerceptionControlPolicy(nn.Module):
    """A camera policy in two Bayesian parts: perception, then control.

    ``perception`` (a :class:`NormalizedPolicy` around a :class:`DropoutVGG`) maps the frame
    stack to the state it shows, as mean and log-variance. It is trained with the
    heteroscedastic loss (the vision job: the faithful one) on the simulator's states
    (privileged labels that exist for every rendered frame, the demonstrations' and the
    learner's own). ``controller`` (a
    :class:`NormalizedPolicy` around a :class:`BayesianMLP`) maps the state estimate to the
    expert's control. Each ``(sin, cos)`` pair named in ``unit_pairs`` is projected back onto
    the unit circle before the controller sees it.

    ``features`` is the perception's convolutional trunk and ``head`` its dense head followed by
    the controller, so the fast scheme (:func:`mc_predict_head`) runs the trunk once,
    deterministically, and MC dropout over the perception's dense head and the controller.
    Full MC (:func:`mc_predict`) samples every dropout mask. Both report, beside the control's
    moments, the moments of the state estimate itself (``MCPrediction.state``, from
    ``forward_with_state`` / ``head_with_state``, in units of ``state_scale``). ``perception``
    may be a :class:`PerceptionEnsemble`: a draw is then a member and its masks.

    Args:
        perception: Raw images ``(batch, *input_shape)`` -> raw state features.
        controller: Raw state features -> raw control.
        unit_pairs: Index pairs ``(sin, cos)`` of the state features.
    """

    def __init__(
        self,
        perception: nn.Module,
        controller: nn.Module,
        unit_pairs: Sequence[tuple[int, int]] = ((2, 3),),
    ) -> None:
        super().__init__()
        features = int(getattr(perception, "output_dim", -1))
        inputs = tuple(getattr(controller, "input_shape", ()))
        if inputs != (features,):
            raise ValueError(
                f"controller input shape {inputs} must be the perception's output ({features},)"
            )
        pairs = [(int(a), int(b)) for a, b in unit_pairs]
        if any(not (0 <= i < features) for pair in pairs for i in pair):
            raise ValueError(f"unit_pairs {pairs} must index the {features} state features")
        self.perception = perception
        self.controller = controller
        self.unit_pairs = pairs

    @property
    def input_shape(self) -> tuple[int, ...]:
        """Shape of one raw observation (the perception's)."""
        return tuple(self.perception.input_shape)

    @property
    def output_dim(self) -> int:
        """Dimension of the predicted control."""
        return int(self.controller.output_dim)

    @property
    def state_scale(self) -> torch.Tensor:
        """The perception's label standard deviation: the unit of the state moments."""
        return self.perception.target_std

    def feature_dropout_layers(self) -> list[nn.Module]:
        """The dropout layers ``mc_predict_head`` switches off while computing ``features``:
        the perception's convolutional (spatial) ones."""
        return [
            layer
            for layer in concrete_dropout_layers(self.perception)
            if isinstance(layer, SpatialConcreteDropout)
        ]

    def _project(self, estimate: torch.Tensor) -> torch.Tensor:
        if not self.unit_pairs:
            return estimate
        columns = list(estimate.unbind(1))
        for sin_index, cos_index in self.unit_pairs:
            radius = torch.sqrt(columns[sin_index] ** 2 + columns[cos_index] ** 2)
            radius = radius.clamp_min(1e-6)
            columns[sin_index] = columns[sin_index] / radius
            columns[cos_index] = columns[cos_index] / radius
        return torch.stack(columns, 1)

    def state_estimate(self, x: torch.Tensor) -> torch.Tensor:
        """The state the perception reads from raw images ``(batch, state features)``, with
        each ``(sin, cos)`` pair on the unit circle."""
        return self._project(self.perception(x)[0])

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The perception's convolutional trunk (every member's, for an ensemble)."""
        return _split_model(self.perception)[0](x)

    def head_with_state(self, features: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The perception's dense head, then the controller: raw ``(mean, log_var)`` of the
        control and ``(mean, log_var)`` of the state estimate it was computed from."""
        return self._control_from_state(*_split_model(self.perception)[1](features))

    def head(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw ``(mean, log_var)`` of the control from :meth:`features`."""
        return self.head_with_state(features)[:2]

    def forward_with_state(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Raw ``(mean, log_var)`` of the control and of the state estimate, from images."""
        return self._control_from_state(*self.perception(x))

    def _control_from_state(
        self, state_mean: torch.Tensor, state_log_var: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        mean, log_var = self.controller(self._project(state_mean))
        return mean, log_var, state_mean, state_log_var

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw ``(mean, log_var)`` of the control from raw images."""
        return self.forward_with_state(x)[:2]

    def model_config(self) -> dict[str, Any]:
        """Plain-type description used by :func:`save_checkpoint`."""
        return {
            "type": "PerceptionControlPolicy",
            "perception": _model_config_of(self.perception),
            "controller": _model_config_of(self.controller),
            "unit_pairs": [list(pair) for pair in self.unit_pairs],
        }


def _build_perception_control(config: Mapping[str, Any]) -> nn.Module:
    return PerceptionControlPolicy(
        build_model_from_config(config["perception"]),
        build_model_from_config(config["controller"]),
        [tuple(pair) for pair in config["unit_pairs"]],
    )


register_model_type("PerceptionControlPolicy", _build_perception_control)


def _split_model(model: nn.Module):
    """``(features, head)`` callables in raw units for a model with a trunk and a head."""
    if isinstance(model, NormalizedPolicy):
        core = model.core

        def features(x: torch.Tensor) -> torch.Tensor:
            return core.features((x - model.obs_mean) / model.obs_std)

        def head(f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            mean_n, log_var_n = core.head(f)
            return (
                mean_n * model.target_std + model.target_mean,
                log_var_n + 2.0 * torch.log(model.target_std),
            )

        return features, head, core
    return model.features, model.head, model


def mc_predict_head(
    model: nn.Module, x: torch.Tensor | np.ndarray, num_samples: int
) -> MCPrediction:
    """The fast scheme: the trunk once, deterministically; MC dropout over the head only.

    The convolutional trunk runs once with its (spatial) dropout off — its expectation under
    inverted dropout — and only the dense head's dropout is sampled ``num_samples`` times, in
    one batched pass over the repeated features. The cost is one trunk pass plus ``K`` head
    passes instead of ``K`` full passes; the epistemic variance then reflects the head's
    dropout alone (a last-layers MC-dropout approximation). With a :class:`PerceptionEnsemble`
    inside, every member's trunk runs once and each draw goes through one member's head, so
    the members' disagreement stays in the variance.

    Args:
        model: A :class:`DropoutVGG`, a :class:`NormalizedPolicy` around one, or a
            :class:`PerceptionControlPolicy` (anything with ``features`` and ``head``; a model
            with ``feature_dropout_layers()`` has exactly those switched off for the trunk).
        x: Inputs ``(batch, *input_shape)``.
        num_samples: ``K >= 1``.
    """
    x, num_samples = _prepare_mc_input(model, x, num_samples)
    features, head, core = _split_model(model)
    batch = x.shape[0]
    if hasattr(core, "feature_dropout_layers"):  # e.g. PerceptionControlPolicy
        trunk_layers = list(core.feature_dropout_layers())
    else:
        trunk_layers = [
            layer
            for layer in concrete_dropout_layers(core)
            if isinstance(layer, SpatialConcreteDropout)
        ]
    with _mc_mode(model, force_sampling=True):
        previous = [layer.sample for layer in trunk_layers]
        try:
            for layer in trunk_layers:
                layer.sample = False
            shared = features(x)
        finally:
            for layer, flag in zip(trunk_layers, previous, strict=True):
                layer.sample = flag
        if core is model and hasattr(model, "head_with_state"):
            head = model.head_with_state
        mean, log_var, state = _sampled_outputs(
            head, shared.repeat(num_samples, 1), num_samples * batch
        )
        return _moments(*_by_sample(num_samples, batch, mean, log_var, state, model))
