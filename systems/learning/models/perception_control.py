"""``PerceptionControlPolicy``: perception (frames -> state) then a Bayesian controller."""

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn

from systems.learning.checkpoints import (
    _model_config_of,
    build_model_from_config,
    register_model_type,
)
from systems.learning.dropout import SpatialConcreteDropout, concrete_dropout_layers
from systems.learning.feature_novelty import FeatureNovelty
from systems.learning.prediction import _split_model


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

    ``novelty`` (a :class:`FeatureNovelty` fitted on the training frames' :meth:`features`,
    or ``None``) scores how far a frame's trunk features lie from the training ones; the fast
    scheme reports it as ``MCPrediction.novelty``.

    Args:
        perception: Raw images ``(batch, *input_shape)`` -> raw state features.
        controller: Raw state features -> raw control.
        unit_pairs: Index pairs ``(sin, cos)`` of the state features.
        novelty: The trunk features' novelty, or ``None`` (:meth:`set_novelty` sets it later).
    """

    def __init__(
        self,
        perception: nn.Module,
        controller: nn.Module,
        unit_pairs: Sequence[tuple[int, int]] = ((2, 3),),
        novelty: FeatureNovelty | None = None,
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
        self.register_module("novelty", None)
        if novelty is not None:
            self.set_novelty(novelty)

    def set_novelty(self, novelty: FeatureNovelty | None) -> None:
        """Sets (or with ``None`` removes) the trunk features' novelty.

        Raises:
            ValueError: If ``novelty`` expects features of another width than :meth:`features`.
        """
        if novelty is not None:
            with torch.no_grad():
                width = int(self.features(torch.zeros((1, *self.input_shape))).shape[1])
            if novelty.feature_dim != width:
                raise ValueError(
                    f"novelty expects features of width {novelty.feature_dim}, "
                    f"the perception's trunk gives {width}"
                )
        self.novelty = novelty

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
            "novelty": None if self.novelty is None else self.novelty.model_config(),
        }


def _build_perception_control(config: Mapping[str, Any]) -> nn.Module:
    novelty = config.get("novelty")
    return PerceptionControlPolicy(
        build_model_from_config(config["perception"]),
        build_model_from_config(config["controller"]),
        [tuple(pair) for pair in config["unit_pairs"]],
        None
        if novelty is None
        else FeatureNovelty(int(novelty["feature_dim"]), int(novelty["dims"])),
    )


register_model_type("PerceptionControlPolicy", _build_perception_control)
