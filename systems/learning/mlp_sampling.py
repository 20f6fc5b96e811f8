"""The Monte-Carlo dropout pass of a :class:`BayesianMLP` with every layer's mask drawn at once.

The layer-by-layer pass draws one uniform tensor per dropout layer and turns each into its mask
with a dozen small tensor operations; at one observation and ``K = 50`` samples those
operations cost more than the matrix products. :class:`FusedMLPSampler` draws the uniforms of
every layer in one call (the same numbers in the same order: one draw of their total size,
split layer by layer) and applies the mask formula once to all of them, with each layer's drop
rate, prior logit and temperature laid out per element. Per element the arithmetic is the
layer's own (:meth:`ConcreteDropout.sample_mask`), so the result equals the layer-by-layer
pass bit for bit (``tests/systems/learning/test_networks.py`` checks it).
"""

import torch
from torch import nn

from systems.learning.checks import _EPS
from systems.learning.dropout import ConcreteDropout
from systems.learning.models.mlp import BayesianMLP, NormalizedPolicy


def fused_sampler(model: nn.Module) -> "FusedMLPSampler | None":
    """A :class:`FusedMLPSampler` for ``model`` when it is a :class:`BayesianMLP` (or a
    :class:`NormalizedPolicy` around one) whose layers are plain concrete-dropout linears;
    ``None`` for any other model (it keeps the layer-by-layer pass)."""
    core = model.core if type(model) is NormalizedPolicy else model
    if type(core) is not BayesianMLP:
        return None
    layers = [*core.hidden, core.output]
    if any(type(layer) is not ConcreteDropout for layer in layers):
        return None
    if any(type(layer.layer) is not nn.Linear for layer in layers):
        return None
    return FusedMLPSampler(model, core, layers)


class FusedMLPSampler:
    """``(x, K) -> (means, log_vars)`` of shape ``(K, batch, output_dim)``: the sampled
    outputs of ``K`` dropout masks per input row, in raw units when the model normalises.

    Reads the weights and drop rates at every call (a changed ``p_logit`` rebuilds the
    per-element constants). Call it under ``torch.inference_mode``.

    Args:
        model: The model the sampler belongs to (a :class:`NormalizedPolicy` or the core).
        core: The :class:`BayesianMLP`.
        layers: The core's dropout layers, input layer first.
    """

    def __init__(self, model: nn.Module, core: BayesianMLP, layers: list[ConcreteDropout]):
        self.normalizer = model if model is not core else None
        self.core, self.layers = core, layers
        self.widths = [layer.layer.in_features for layer in layers]
        self._constants: tuple | None = None

    def _per_element(self, rows: int, dtype: torch.dtype, device) -> tuple:
        """``(sizes, prior_logit, temperature, keep)`` laid out over one draw for ``rows``
        input rows on ``device``, rebuilt when a layer's rates change."""
        rates = [layer._rates(dtype) for layer in self.layers]
        cached = self._constants
        if (
            cached is not None
            and cached[0] == (rows, dtype, device)
            and all(a is b for a, b in zip(cached[1], rates, strict=True))
        ):
            return cached[2]
        sizes = [rows * width for width in self.widths]
        prior = torch.cat([r[1].expand(n) for r, n in zip(rates, sizes, strict=True)])
        temperature = torch.cat(
            [
                torch.full((n,), layer.temperature, dtype=dtype, device=device)
                for layer, n in zip(self.layers, sizes, strict=True)
            ]
        )
        keep = torch.cat([(1.0 - r[0]).expand(n) for r, n in zip(rates, sizes, strict=True)])
        constants = (sizes, prior, temperature, keep)
        self._constants = ((rows, dtype, device), rates, constants)
        return constants

    def _masks(self, rows: int, dtype: torch.dtype, device) -> tuple[torch.Tensor, ...]:
        sizes, prior, temperature, keep = self._per_element(rows, dtype, device)
        u = torch.rand(sum(sizes), dtype=dtype, device=device)
        drop_logit = prior + torch.log(u + _EPS) - torch.log(1.0 - u + _EPS)
        z = torch.sigmoid(drop_logit / temperature)
        return torch.split((1.0 - z) / keep, sizes)

    def __call__(self, x: torch.Tensor, num_samples: int) -> tuple[torch.Tensor, torch.Tensor]:
        batch = x.shape[0]
        x = self._normalized(x)
        rows = num_samples * batch
        masks = self._masks(rows, x.dtype, x.device)
        h = (masks[0].view(num_samples, batch, -1) * x).reshape(rows, -1)
        mean, log_var = self._layers(h, masks[1:])
        d = mean.shape[1]
        return mean.reshape(num_samples, batch, d), log_var.reshape(num_samples, batch, d)

    def mean(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The deterministic pass, every mask off (their expectation): raw ``(mean,
        log_var)`` of shape ``(batch, output_dim)``."""
        return self._layers(self._normalized(x), None)

    def _normalized(self, x: torch.Tensor) -> torch.Tensor:
        normalizer = self.normalizer
        if normalizer is None:
            return x
        return (x - normalizer.obs_mean) / normalizer.obs_std

    def _layers(
        self, h: torch.Tensor, masks: tuple[torch.Tensor, ...] | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The layers from the (masked) input rows ``h``; ``masks``: the hidden layers'
        inputs' masks (``None``: none)."""
        core = self.core
        rows = h.shape[0]
        for index, layer in enumerate(self.layers):
            if index and masks is not None:
                h = h * masks[index - 1].view(rows, -1)
            h = layer.layer(h)
            if index < len(self.layers) - 1:
                h = core.activation(h)
        d = core.config.output_dim
        mean, log_var = h[:, :d], h[:, d:]
        normalizer = self.normalizer
        if normalizer is not None:
            mean = mean * normalizer.target_std + normalizer.target_mean
            log_var = log_var + 2.0 * torch.log(normalizer.target_std)
        return mean, log_var
