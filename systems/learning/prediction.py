"""Monte-Carlo dropout prediction: one batched pass (``mc_predict``), K passes
(``mc_predict_sequential``, the benchmark's baseline), the fast trunk-once scheme
(``mc_predict_head``) and the deterministic pass with every dropout off (``mean_predict``)."""

import numbers
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import nn

from systems.learning.dropout import (
    SpatialConcreteDropout,
    concrete_dropout_layers,
    dropout_sampling,
)
from systems.learning.mlp_sampling import fused_sampler
from systems.learning.models.mlp import NormalizedPolicy
from systems.learning.protocols import FixedInputShape, StateEstimate, StateHead, TrunkDropout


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
        novelty: For a model with a fitted ``novelty`` (:class:`FeatureNovelty`), the fast
            scheme's novelty of each observation's trunk features, shape ``(batch,)``;
            ``None`` otherwise.
    """

    mean: torch.Tensor
    epistemic: torch.Tensor
    aleatoric: torch.Tensor
    total: torch.Tensor
    state: "MCPrediction | None" = None
    novelty: torch.Tensor | None = None

    @staticmethod
    def concatenate(parts: Sequence["MCPrediction"]) -> "MCPrediction":
        """The predictions of consecutive batches, joined along the batch dimension."""
        if not parts:
            raise ValueError("MCPrediction.concatenate needs at least one part")
        states = [part.state for part in parts]
        if any(state is None for state in states) and not all(state is None for state in states):
            raise ValueError("MCPrediction.concatenate: either every part has a state or none")
        novelties = [part.novelty for part in parts]
        if any(n is None for n in novelties) and not all(n is None for n in novelties):
            raise ValueError("MCPrediction.concatenate: either every part has a novelty or none")
        return MCPrediction(
            mean=torch.cat([part.mean for part in parts]),
            epistemic=torch.cat([part.epistemic for part in parts]),
            aleatoric=torch.cat([part.aleatoric for part in parts]),
            total=torch.cat([part.total for part in parts]),
            state=None if states[0] is None else MCPrediction.concatenate(states),
            novelty=None if novelties[0] is None else torch.cat(novelties),
        )


def _input_shape_of(model: nn.Module) -> tuple[int, ...] | None:
    """``model.input_shape`` where it declares one."""
    if isinstance(model, FixedInputShape) and model.input_shape is not None:
        return tuple(model.input_shape)
    return None


def _prepare_mc_input(
    model: nn.Module,
    x: torch.Tensor | np.ndarray,
    num_samples: int,
    input_shape: tuple[int, ...] | None,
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
    if input_shape is not None:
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
    return model.forward_with_state if isinstance(model, StateEstimate) else model


@contextmanager
def _mc_mode(model: nn.Module, sampled_layers: Sequence[nn.Module] | None) -> Iterator[None]:
    """Eval mode and ``torch.inference_mode``, with sampling forced on in ``sampled_layers``
    (``None``: the layers' own flags)."""
    was_training = model.training
    if was_training:  # eval()/train() walk every module: skip them when already in eval mode
        model.eval()  # e.g. batch norm uses running statistics; dropout is governed by `sample`
    try:
        if sampled_layers is not None:
            with dropout_sampling(sampled_layers, True), torch.inference_mode():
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
    A caller that predicts with one model many times binds it once
    (:class:`MonteCarloDropout`, the same computation).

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
    return MonteCarloDropout(model, force_sampling)(x, num_samples)


class MonteCarloDropout:
    """:func:`mc_predict` bound to one model: its dropout layers, its forward and its input
    shape are looked up once, so a policy's thousands of decisions per rollout pay only for
    the batched pass (the layers' weights and drop rates are still read at every call). A
    :class:`BayesianMLP` gets :class:`FusedMLPSampler`: the same pass with every layer's
    mask drawn and formed at once, bit-identical and about 1.5x faster at ``K = 50``.

    Args:
        model: The network.
        force_sampling: See :func:`mc_predict`.
        fused: Use :class:`FusedMLPSampler` where the model allows it (false: the
            layer-by-layer pass, the reference the fused one is tested against).
    """

    def __init__(self, model: nn.Module, force_sampling: bool = True, fused: bool = True) -> None:
        self.model = model
        self.force_sampling = force_sampling
        self._layers = concrete_dropout_layers(model)
        self._forward = _forward_of(model)
        self._input_shape = _input_shape_of(model)
        self._fused = fused_sampler(model) if force_sampling and fused else None

    def __call__(self, x: torch.Tensor | np.ndarray, num_samples: int) -> MCPrediction:
        """``mc_predict(model, x, num_samples)``."""
        model = self.model
        x, num_samples = _prepare_mc_input(model, x, num_samples, self._input_shape)
        batch = x.shape[0]
        if self._fused is not None:  # a BayesianMLP: every mask in one draw, the same numbers
            with torch.inference_mode():
                return _moments(*self._fused(x, num_samples))
        with _mc_mode(model, self._layers if self.force_sampling else None):
            repeated = x.repeat(num_samples, *([1] * (x.ndim - 1)))
            mean, log_var, state = _sampled_outputs(self._forward, repeated, num_samples * batch)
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
    x, num_samples = _prepare_mc_input(model, x, num_samples, _input_shape_of(model))
    batch = x.shape[0]
    with _mc_mode(model, concrete_dropout_layers(model) if force_sampling else None):
        samples = [_sampled_outputs(_forward_of(model), x, batch) for _ in range(num_samples)]
        # Joined sample-major, the layout of mc_predict's one batched pass.
        mean, log_var = (torch.cat([sample[i] for sample in samples]) for i in (0, 1))
        state = None
        if samples[0][2] is not None:
            state = tuple(torch.cat([sample[2][i] for sample in samples]) for i in (0, 1))
        return _moments(*_by_sample(num_samples, batch, mean, log_var, state, model))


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
    x, num_samples = _prepare_mc_input(model, x, num_samples, _input_shape_of(model))
    features, head, core = _split_model(model)
    batch = x.shape[0]
    if isinstance(core, TrunkDropout):  # e.g. PerceptionControlPolicy
        trunk_layers = list(core.feature_dropout_layers())
    else:
        trunk_layers = [
            layer
            for layer in concrete_dropout_layers(core)
            if isinstance(layer, SpatialConcreteDropout)
        ]
    with _mc_mode(model, concrete_dropout_layers(model)):
        previous = [layer.sample for layer in trunk_layers]
        try:
            for layer in trunk_layers:
                layer.sample = False
            shared = features(x)
        finally:
            for layer, flag in zip(trunk_layers, previous, strict=True):
                layer.sample = flag
        if core is model and isinstance(model, StateHead):
            head = model.head_with_state
        mean, log_var, state = _sampled_outputs(
            head, shared.repeat(num_samples, 1), num_samples * batch
        )
        moments = _moments(*_by_sample(num_samples, batch, mean, log_var, state, model))
        return with_novelty(moments, model, shared)


def mean_predict(
    model: nn.Module, x: torch.Tensor | np.ndarray, num_samples: int = 1
) -> MCPrediction:
    """The deterministic scheme: the trunk and the head once each, with every dropout off.

    Concrete dropout's masks are ``(1 - z) / (1 - p)``, whose expectation is 1, so the pass
    without masks is the usual mean approximation of Monte-Carlo dropout (Gal and Ghahramani
    2016; ``MeanNetwork`` is the same pass for the forecasts). A :class:`PerceptionEnsemble`
    inside gives its mixture's moments (every member sees every row), on which the controller
    runs once. Nothing is sampled, so the epistemic variance is 0: the scheme suits a switch
    whose signal does not come from the samples, the trunk features' novelty
    (``PolicyConfig.uncertainty_of = "novelty"``), which it reports as ``mc_predict_head``
    does.

    Args:
        model: As for :func:`mc_predict_head` (anything with ``features`` and ``head``).
        x: Inputs ``(batch, *input_shape)``.
        num_samples: Accepted for the schemes' common signature and checked (``>= 1``);
            one pass whatever its value.
    """
    x, _ = _prepare_mc_input(model, x, num_samples, _input_shape_of(model))
    features, head, core = _split_model(model)
    batch = x.shape[0]
    with _mc_mode(model, None), dropout_sampling(model, False):
        shared = features(x)
        if core is model and isinstance(model, StateHead):
            head = model.head_with_state
        mean, log_var, state = _sampled_outputs(head, shared, batch)
        moments = _moments(*_by_sample(1, batch, mean, log_var, state, model))
        return with_novelty(moments, model, shared)


def with_novelty(prediction: MCPrediction, model: nn.Module, features: torch.Tensor):
    """``prediction`` with the novelty of ``features`` ``(batch, D)`` where ``model`` has a
    fitted ``novelty`` (:class:`FeatureNovelty`); unchanged otherwise."""
    novelty = getattr(model, "novelty", None)
    if novelty is None:
        return prediction
    return replace(prediction, novelty=novelty(features).to(prediction.mean.dtype))
