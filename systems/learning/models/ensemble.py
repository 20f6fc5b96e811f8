"""``PerceptionEnsemble``: a deep ensemble of MC-dropout perceptions."""

import copy
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn

from systems.learning.checkpoints import (
    _model_config_of,
    build_model_from_config,
    register_model_type,
)
from systems.learning.dropout import concrete_dropout_layers
from systems.learning.prediction import _split_model


def mixture_moments(
    means: torch.Tensor, log_vars: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(mean, log_var)`` of an equal mixture of Gaussians whose members' moments are
    stacked on dim 0: the mean of the means, and the log of the mean variance plus the
    variance of the means."""
    variance = log_vars.exp().mean(0)
    return means.mean(0), torch.log(variance + means.var(0, unbiased=False))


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

    On the camera job's frames the members' disagreement separates the ticks after a novel
    object appears from those before it far better than one member's MC dropout variance:
    dropout barely reacts to the object, differently initialised members read it differently
    (the figures are in ``docs/decisions.md``).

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
            return mixture_moments(means, torch.stack([log_var for _, log_var in outputs]))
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

    def batched_features(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`features` with the members batched: their trunks' parameters stacked
        (``torch.func.stack_module_state``) and one ``vmap``-ed call instead of a loop.

        Equal to :meth:`features` to float rounding (grouped convolutions sum in another
        order). Not the default: on CPU it is slower than the loop (``make benchmark``,
        section ``vision_ensemble_trunk``); trunk dropout must be off (the fast scheme's).
        """
        if any(layer.sample for layer in concrete_dropout_layers(self)):
            raise ValueError("batched_features needs the trunks' dropout switched off")
        trunks = [_Trunk(member) for member in self.members]
        parameters, buffers = torch.func.stack_module_state(trunks)
        template = copy.deepcopy(trunks[0]).to("meta")

        def one(member_parameters, member_buffers, rows):
            return torch.func.functional_call(template, (member_parameters, member_buffers), rows)

        stacked = torch.func.vmap(one, in_dims=(0, 0, None))(parameters, buffers, x)
        return stacked.permute(1, 0, 2).reshape(x.shape[0], -1)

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


class _Trunk(nn.Module):
    """A member's trunk in raw units, as a module (what ``functional_call`` needs)."""

    def __init__(self, member: nn.Module) -> None:
        super().__init__()
        self.member = member

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _split_model(self.member)[0](x)


def _build_perception_ensemble(config: Mapping[str, Any]) -> nn.Module:
    return PerceptionEnsemble([build_model_from_config(member) for member in config["members"]])


register_model_type("PerceptionEnsemble", _build_perception_ensemble)
