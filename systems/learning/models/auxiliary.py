"""``AuxiliaryTargetPolicy``: a network trained on the control and auxiliary targets, read for
the control alone."""

from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from systems.learning.checkpoints import (
    _model_config_of,
    build_model_from_config,
    register_model_type,
)
from systems.learning.prediction import _split_model


class AuxiliaryTargetPolicy(nn.Module):
    """The first ``control_dim`` outputs of ``network``, whose other outputs were auxiliary
    targets of its fit.

    An end-to-end camera policy trained on the expert's control alone must discover the
    pole's angular rate from the force labels; fitted on the simulator's state beside the
    control (multi-task, as Levine et al. 2016 pretrain the visual layers of their
    visuomotor policies on poses), the trunk learns to read the state and the control is
    read from the same features. At run time only the control is used: ``forward`` and the
    fast scheme's ``head`` return its ``(mean, log_var)``, ``features`` is the network's
    trunk, and every dropout layer stays the network's own (so MC dropout samples the same
    masks for the control and the auxiliary outputs).

    Args:
        network: A :class:`NormalizedPolicy` (around a :class:`DropoutVGG`, or any network
            with ``features`` and ``head``) with ``control_dim + auxiliary`` outputs.
        control_dim: How many leading outputs are the control.
    """

    def __init__(self, network: nn.Module, control_dim: int = 1) -> None:
        super().__init__()
        outputs = int(getattr(network, "output_dim", -1))
        if not (isinstance(control_dim, int) and 1 <= control_dim < outputs):
            raise ValueError(
                f"AuxiliaryTargetPolicy.control_dim must be an integer in [1, {outputs - 1}] "
                f"(the network has {outputs} outputs), got {control_dim!r}"
            )
        self.network = network
        self.control_dim = control_dim

    @property
    def input_shape(self) -> tuple[int, ...]:
        """Shape of one raw observation (the network's)."""
        return tuple(self.network.input_shape)

    @property
    def output_dim(self) -> int:
        """Dimension of the control."""
        return self.control_dim

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The network's trunk features of raw observations."""
        return _split_model(self.network)[0](x)

    def head(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw ``(mean, log_var)`` of the control from :meth:`features`."""
        mean, log_var = _split_model(self.network)[1](features)
        return mean[:, : self.control_dim], log_var[:, : self.control_dim]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw ``(mean, log_var)`` of the control from raw observations."""
        mean, log_var = self.network(x)
        return mean[:, : self.control_dim], log_var[:, : self.control_dim]

    def model_config(self) -> dict[str, Any]:
        """Plain-type description used by :func:`save_checkpoint`."""
        return {
            "type": "AuxiliaryTargetPolicy",
            "network": _model_config_of(self.network),
            "control_dim": self.control_dim,
        }


def _build_auxiliary_target_policy(config: Mapping[str, Any]) -> nn.Module:
    return AuxiliaryTargetPolicy(
        build_model_from_config(config["network"]), int(config["control_dim"])
    )


register_model_type("AuxiliaryTargetPolicy", _build_auxiliary_target_policy)
