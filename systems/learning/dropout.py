"""Concrete Dropout (Gal, Hron & Kendall 2017): dropout layers with a learned drop probability,
and the helpers that switch their sampling and set their regularisers."""

import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import torch
from torch import nn

from systems.learning.checks import _EPS, _logit
from systems.validation import check_count, check_non_negative, check_probability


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
        owner = type(self).__name__
        check_non_negative(
            owner, weight_regularizer=weight_regularizer, dropout_regularizer=dropout_regularizer
        )
        check_probability(owner, init_p=init_p)
        temperature = self.default_temperature if temperature is None else temperature
        if not (math.isfinite(temperature) and temperature > 0):
            raise ValueError(f"temperature must be a finite float > 0, got {temperature!r}")
        if in_features is None:
            in_features = self._infer_in_features(layer)
        check_count(owner, in_features=in_features)
        self.layer = layer
        self.weight_regularizer = float(weight_regularizer)
        self.dropout_regularizer = float(dropout_regularizer)
        self.temperature = float(temperature)
        self.in_features = int(in_features)
        self.sample: bool = True
        self.p_logit = nn.Parameter(torch.tensor(_logit(float(init_p))))
        self._inference_rates: tuple | None = None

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
        p, prior_logit = self._rates(x.dtype)
        u = torch.rand(self._noise_shape(x), dtype=x.dtype, device=x.device)
        drop_logit = prior_logit + torch.log(u + _EPS) - torch.log(1.0 - u + _EPS)
        z = torch.sigmoid(drop_logit / self.temperature)
        return (1.0 - z) / (1.0 - p)

    def _rates(self, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """``(p, log p - log(1 - p))`` in ``dtype``. Under ``torch.inference_mode`` (a
        rollout's decisions) they are computed once per value of ``p_logit`` (its version
        counter moves with every optimiser step and every ``load_state_dict``; its storage
        changes when ``.to()`` or ``.data =`` replaces it); otherwise afresh, with their
        gradient."""
        inference = torch.is_inference_mode_enabled()
        logit, cached = self.p_logit, self._inference_rates
        key = (logit._version, logit.data_ptr(), logit.device, dtype)
        if inference and cached is not None and cached[0] is logit and cached[1] == key:
            return cached[2]
        p = self.p.to(dtype)
        rates = p, torch.log(p + _EPS) - torch.log(1.0 - p + _EPS)
        if inference:
            self._inference_rates = (logit, key, rates)
        return rates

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
def dropout_sampling(
    model: nn.Module | Sequence[ConcreteDropout], enabled: bool
) -> Iterator[nn.Module | Sequence[ConcreteDropout]]:
    """Context manager that sets dropout sampling and restores each layer's flag.

    Args:
        model: Any module (its concrete dropout layers), or the layers themselves (looked up
            once by a caller that samples often).
        enabled: Sampling state inside the context.

    Returns:
        A context manager yielding ``model``.
    """
    layers = concrete_dropout_layers(model) if isinstance(model, nn.Module) else list(model)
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
    check_non_negative(
        "set_regularizers",
        weight_regularizer=weight_regularizer,
        dropout_regularizer=dropout_regularizer,
    )
    method = getattr(model, "set_regularizers", None)
    if callable(method):
        method(weight_regularizer, dropout_regularizer)
        return
    for layer in concrete_dropout_layers(model):
        layer.weight_regularizer = float(weight_regularizer)
        layer.dropout_regularizer = float(dropout_regularizer)
