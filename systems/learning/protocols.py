"""What a model offers, declared as runtime-checkable protocols instead of probed attributes.

The policy system and the Monte-Carlo schemes ask ``isinstance(model, Protocol)``:

* ``TrunkAndHead``: a convolutional trunk and a dropout head (``mc_predict_head``'s fast scheme
  runs the trunk once and samples the head);
* ``TrunkDropout``: which dropout layers belong to the trunk (switched off for it);
* ``StateEstimate``: a perception-then-control model that also reports its state estimate
  (``PolicyConfig.uncertainty_of = "state"``);
* ``StateHead``: the fast scheme's head that also returns the state estimate;
* ``FixedInputShape``: the per-sample input shape a model checks its inputs against;
* ``Checkpointable``: a plain-type ``model_config()`` the checkpoints rebuild it from.
"""

from typing import Protocol, runtime_checkable

import torch
from torch import nn


@runtime_checkable
class TrunkAndHead(Protocol):
    """A trunk ``features(x)`` and a head ``head(features) -> (mean, log_var)``."""

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The trunk's features of the input batch."""
        ...

    def head(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The head's ``(mean, log_var)`` from the trunk's features."""
        ...


@runtime_checkable
class TrunkDropout(Protocol):
    """The dropout layers of the trunk (the fast scheme switches exactly these off)."""

    def feature_dropout_layers(self) -> list[nn.Module]:
        """The trunk's dropout layers."""
        ...


@runtime_checkable
class StateEstimate(Protocol):
    """A model whose forward pass also returns the moments of a state estimate."""

    def forward_with_state(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(mean, log_var, state_mean, state_log_var)``."""
        ...


@runtime_checkable
class StateHead(Protocol):
    """A head that also returns the moments of the state estimate."""

    def head_with_state(self, features: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(mean, log_var, state_mean, state_log_var)`` from the trunk's features."""
        ...


@runtime_checkable
class FixedInputShape(Protocol):
    """A model with a fixed per-sample input shape."""

    input_shape: tuple[int, ...]


@runtime_checkable
class Checkpointable(Protocol):
    """A model the checkpoints can rebuild: ``model_config()`` has a ``"type"`` string."""

    def model_config(self) -> dict:
        """Plain types only (weights are saved apart)."""
        ...
