"""``DropoutVGG``: the convolutional Bayesian network of the camera learners."""

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from systems.learning.checkpoints import register_model_type
from systems.learning.dropout import (
    ConcreteDropout,
    SpatialConcreteDropout,
    concrete_dropout_layers,
    total_regularization,
)
from systems.validation import check_count, check_probability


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
        owner = "DropoutVGGConfig"
        if len(self.input_shape) != 3 or min(self.input_shape) < 1:
            raise ValueError(
                f"{owner}.input_shape must be (channels, height, width), got {self.input_shape}"
            )
        check_count(
            owner,
            output_dim=self.output_dim,
            convs_per_block=self.convs_per_block,
            hidden=self.hidden,
        )
        for width in self.channels:
            check_count(owner, **{"channels entry": width})
        pooled = 2 ** len(self.channels)
        if self.input_shape[1] % pooled or self.input_shape[2] % pooled:
            raise ValueError(
                f"{owner}.input_shape height and width must be divisible by "
                f"2**len(channels) = {pooled}, got {self.input_shape}"
            )
        check_probability(owner, init_dropout_p=self.init_dropout_p)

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
