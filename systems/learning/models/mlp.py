"""The dense Bayesian policy (``BayesianMLP``) and ``NormalizedPolicy``, which maps raw
observations to raw-unit mean and log-variance around a network trained in normalised units."""

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np
import torch
from torch import nn

from systems.learning.checkpoints import (
    _model_config_of,
    build_model_from_config,
    register_model_type,
)
from systems.learning.dropout import (
    ConcreteDropout,
    concrete_dropout_layers,
    set_regularizers,
    total_regularization,
)
from systems.validation import check_choice, check_count, check_non_negative, check_probability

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
        owner = "BayesianMLPConfig"
        check_count(owner, input_dim=self.input_dim, output_dim=self.output_dim)
        hidden = tuple(self.hidden_sizes)
        for index, width in enumerate(hidden):
            check_count(owner, **{f"hidden_sizes[{index}]": width})
        # Normalise to plain Python types so to_dict() is weights_only-loadable.
        object.__setattr__(self, "input_dim", int(self.input_dim))
        object.__setattr__(self, "output_dim", int(self.output_dim))
        object.__setattr__(self, "hidden_sizes", tuple(int(w) for w in hidden))
        check_choice(owner, "activation", self.activation, sorted(_ACTIVATIONS))
        check_non_negative(
            owner,
            weight_regularizer=self.weight_regularizer,
            dropout_regularizer=self.dropout_regularizer,
        )
        check_probability(owner, init_dropout_p=self.init_dropout_p)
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


register_model_type("BayesianMLP", _build_bayesian_mlp)
register_model_type("NormalizedPolicy", _build_normalized_policy)
