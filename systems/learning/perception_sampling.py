"""The fast schemes' passes of a camera policy with its perception members side by side.

:func:`mc_predict_head` on a :class:`PerceptionControlPolicy` runs each member's trunk in turn,
deals the ``K`` draws to the members in random order and sends every member's rows through its
own head, then the controller: at one observation some 300 small tensor operations, whose
overhead costs more than the arithmetic on a CPU. :class:`StackedPerceptionSampler` computes the
same estimator with the members stacked:

* the trunks run as one network of grouped convolutions (group ``m`` is member ``m``'s weights,
  each member's normalised frames its own input channels), in ``channels_last`` layout, where
  the CPU's convolution and pooling kernels are several times faster at one image;
* member ``m`` gets the draws ``m, m + M, m + 2M, ...`` of the ``K`` per observation (``K / M``
  each, the first ``K mod M`` members one more: the counts the reference's random deal gives at
  one observation; the moments do not depend on the order of the draws);
* every dense-layer mask of every member is drawn in one call and formed with the layer's own
  arithmetic (:meth:`ConcreteDropout.sample_mask`), and the members' dense layers run as one
  batched matrix product;
* the controller's draws go through its :class:`FusedMLPSampler`, one mask per draw.

:meth:`StackedPerceptionSampler.mean` is :func:`mean_predict`'s deterministic pass with the same
layout (no masks, one row per member, the controller once on the members' mixture).

The trunk agrees with the reference to float rounding (grouped convolutions sum in another
order); with dropout sampled, the draws are other random numbers, so the two agree in
distribution. ``tests/systems/learning/test_perception_sampling.py`` checks the sampled pass
against :func:`mc_predict_head` and the deterministic one against :func:`mean_predict`.
"""

import functools
from dataclasses import replace

import torch
from torch import nn

from systems.learning.checks import _EPS
from systems.learning.dropout import ConcreteDropout, SpatialConcreteDropout
from systems.learning.mlp_sampling import FusedMLPSampler, fused_sampler
from systems.learning.models.ensemble import PerceptionEnsemble, mixture_moments
from systems.learning.models.mlp import NormalizedPolicy
from systems.learning.models.perception_control import PerceptionControlPolicy
from systems.learning.models.vgg import DropoutVGG
from systems.learning.prediction import MCPrediction, _moments, _prepare_mc_input, with_novelty


def stacked_sampler(model: nn.Module) -> "StackedPerceptionSampler | None":
    """A :class:`StackedPerceptionSampler` for ``model`` when it is a
    :class:`PerceptionControlPolicy` whose perception is one :class:`NormalizedPolicy` around a
    :class:`DropoutVGG` (or a :class:`PerceptionEnsemble` of them with one architecture) and
    whose controller has a :class:`FusedMLPSampler`; ``None`` otherwise (the model keeps
    :func:`mc_predict_head`)."""
    if type(model) is not PerceptionControlPolicy:
        return None
    perception = model.perception
    members = list(perception.members) if type(perception) is PerceptionEnsemble else [perception]
    if any(type(m) is not NormalizedPolicy or type(m.core) is not DropoutVGG for m in members):
        return None
    if any(m.core.config != members[0].core.config for m in members):
        return None
    if _trunk_plan(members[0].core.trunk) is None:
        return None
    controller = fused_sampler(model.controller)
    if controller is None:
        return None
    return StackedPerceptionSampler(model, members, controller)


def _trunk_plan(trunk: nn.Sequential) -> list[str] | None:
    """The trunk's layers as ``"conv"``, ``"relu"`` and ``"pool"`` (``None`` where a layer is
    none of a 3x3 convolution, with or without spatial dropout, a ReLU or a 2x2 max-pool)."""
    plan = []
    for layer in trunk:
        if type(layer) is SpatialConcreteDropout:
            layer = layer.layer
        if type(layer) is nn.Conv2d:
            if layer.stride != (1, 1) or layer.dilation != (1, 1) or layer.groups != 1:
                return None
            if layer.bias is None or layer.padding_mode != "zeros":
                return None
            plan.append("conv")
        elif type(layer) is nn.ReLU:
            plan.append("relu")
        elif type(layer) is nn.MaxPool2d and layer.kernel_size in (2, (2, 2)):
            stride = layer.stride if layer.stride is not None else layer.kernel_size
            if stride not in (2, (2, 2)) or layer.padding not in (0, (0, 0)):
                return None
            plan.append("pool")
        else:
            return None
    return plan


def _pool_before_relu(plan: list[str]) -> list[str]:
    """``plan`` with every ReLU that a max-pool follows moved after it: ReLU and max-pooling
    commute exactly (both are monotone; NaN passes through both), and the ReLU then runs on
    a quarter of the elements."""
    plan = list(plan)
    for index in range(len(plan) - 1):
        if plan[index] == "relu" and plan[index + 1] == "pool":
            plan[index], plan[index + 1] = "pool", "relu"
    return plan


def _convolutions(trunk: nn.Sequential) -> list[nn.Conv2d]:
    return [
        layer.layer if type(layer) is SpatialConcreteDropout else layer
        for layer in trunk
        if type(layer) in (SpatialConcreteDropout, nn.Conv2d)
    ]


class _Stacked:
    """The members' weights stacked: grouped-convolution kernels (``channels_last``), the dense
    layers' transposed weights ``(M, in, out)`` and biases ``(M, 1, out)``, the scalings, and
    each dense dropout layer's ``(prior logit, temperature, 1 - p)`` per member ``(M, 1, 1)``."""

    def __init__(self, members: list[NormalizedPolicy]) -> None:
        cores = [member.core for member in members]
        self.plan = _pool_before_relu(_trunk_plan(cores[0].trunk))
        per_member = [_convolutions(core.trunk) for core in cores]
        self.kernels = [
            (
                torch.cat([convs[i].weight for convs in per_member]).contiguous(
                    memory_format=torch.channels_last
                ),
                torch.cat([convs[i].bias for convs in per_member]),
                per_member[0][i].padding,
            )
            for i in range(len(per_member[0]))
        ]
        self.obs_mean = torch.stack([member.obs_mean for member in members])
        self.obs_std = torch.stack([member.obs_std for member in members])
        self.target_mean = torch.stack([member.target_mean for member in members])[:, None]
        self.target_std = torch.stack([member.target_std for member in members])[:, None]
        self.dense = [self._layer([core.dense for core in cores])]
        self.dense.append(self._layer([core.output for core in cores]))

    @staticmethod
    def _layer(layers: list[ConcreteDropout]) -> tuple[torch.Tensor, ...]:
        weight = torch.stack([layer.layer.weight.t() for layer in layers])
        bias = torch.stack([layer.layer.bias for layer in layers])[:, None]
        rates = [layer._rates(weight.dtype) for layer in layers]
        prior = torch.stack([rate[1] for rate in rates]).reshape(-1, 1, 1)
        keep = torch.stack([1.0 - rate[0] for rate in rates]).reshape(-1, 1, 1)
        temperature = torch.tensor([layer.temperature for layer in layers], dtype=weight.dtype)
        return weight, bias, prior, temperature.reshape(-1, 1, 1), keep


class StackedPerceptionSampler:
    """``(x, K) -> MCPrediction``: :func:`mc_predict_head` of a camera policy with its
    perception members side by side (the module docstring has the layout).

    The stacked weights are rebuilt whenever a parameter or buffer of the perception changes
    (an optimiser step, ``load_state_dict``, ``.to()``). Runs under ``torch.inference_mode``.

    Args:
        model: The :class:`PerceptionControlPolicy`.
        members: Its perception's members (one for a single perception).
        controller: The controller's :class:`FusedMLPSampler`.
    """

    def __init__(
        self,
        model: PerceptionControlPolicy,
        members: list[NormalizedPolicy],
        controller: FusedMLPSampler,
    ) -> None:
        self.model, self.members, self.controller = model, members, controller
        self._tensors = [
            *(t for m in members for t in m.parameters()),
            *(t for m in members for t in m.buffers()),
        ]
        self._stacked: tuple | None = None

    def stacked(self) -> _Stacked:
        """The members' stacked weights, rebuilt when any of them changed."""
        key = tuple((t._version, t.data_ptr(), t.device, t.dtype) for t in self._tensors)
        if self._stacked is None or self._stacked[0] != key:
            with torch.inference_mode():
                self._stacked = (key, _Stacked(self.members))
        return self._stacked[1]

    def features(self, x: torch.Tensor, stacked: _Stacked) -> torch.Tensor:
        """Every member's trunk features ``(M, batch, features)``, in its own flattening."""
        members = len(self.members)
        inputs = (x[:, None] - stacked.obs_mean) / stacked.obs_std
        h = inputs.flatten(1, 2).contiguous(memory_format=torch.channels_last)
        kernels = iter(stacked.kernels)
        for step in stacked.plan:
            if step == "conv":
                weight, bias, padding = next(kernels)
                h = nn.functional.conv2d(h, weight, bias, padding=padding, groups=members)
            elif step == "relu":
                h = torch.relu(h)
            else:
                h = nn.functional.max_pool2d(h, 2)
        batch = x.shape[0]
        return h.contiguous().reshape(batch, members, -1).transpose(0, 1)

    def __call__(self, x: torch.Tensor, num_samples: int) -> MCPrediction:
        """The fast scheme's moments of ``x`` ``(batch, *input_shape)`` from ``num_samples``
        draws per observation."""
        model = self.model
        x, num_samples = _prepare_mc_input(model, x, num_samples, model.input_shape)
        with torch.inference_mode():
            stacked = self.stacked()
            features = self.features(x, stacked)
            state_mean, state_log_var = self._heads(features, stacked, num_samples)
            kept = self._kept(num_samples, state_mean.device)
            state_mean, state_log_var = state_mean[kept], state_log_var[kept]
            draws, batch = num_samples, x.shape[0]
            rows = model._project(state_mean.reshape(draws * batch, -1))
            mean, log_var = self.controller(rows, 1)
            scale = model.state_scale
            moments = _moments(
                mean.reshape(draws, batch, -1),
                log_var.reshape(draws, batch, -1),
                (state_mean, state_log_var, scale),
            )
            return with_novelty(moments, model, features.transpose(0, 1).reshape(batch, -1))

    def mean(self, x: torch.Tensor, num_samples: int = 1) -> MCPrediction:
        """:func:`mean_predict` of ``x`` with the members side by side: every dropout off, the
        members' dense heads as one batched product, their mixture's moments (a single
        perception's own), then the controller once (``num_samples`` is checked, not used)."""
        model = self.model
        x, _ = _prepare_mc_input(model, x, num_samples, model.input_shape)
        with torch.inference_mode():
            stacked = self.stacked()
            features = self.features(x, stacked)
            state_mean, state_log_var = self._mixture(features, stacked)
            mean, log_var = self.controller.mean(model._project(state_mean))
            scale = model.state_scale
            state = _one_draw(state_mean / scale, state_log_var - 2.0 * torch.log(scale))
            moments = replace(_one_draw(mean, log_var), state=state)
            batch = x.shape[0]
            return with_novelty(moments, model, features.transpose(0, 1).reshape(batch, -1))

    def _mixture(
        self, features: torch.Tensor, stacked: _Stacked
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The members' dense heads without masks, then raw state ``(mean, log_var)`` of
        shape ``(batch, state)``: a :class:`PerceptionEnsemble`'s mixture moments with
        sampling off (mean of the means; log of the mean variance plus the means' variance)."""
        dense, output = stacked.dense
        h = torch.relu(torch.baddbmm(dense[1], features, dense[0]))
        out = torch.baddbmm(output[1], h, output[0])
        dim = out.shape[2] // 2
        means = out[..., :dim] * stacked.target_std + stacked.target_mean
        log_vars = out[..., dim:] + 2.0 * torch.log(stacked.target_std)
        if len(self.members) == 1:
            return means[0], log_vars[0]
        return mixture_moments(means, log_vars)

    def _heads(
        self, features: torch.Tensor, stacked: _Stacked, num_samples: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The members' dense heads: raw state ``(mean, log_var)`` of shape
        ``(M * ceil(K / M), batch, state)``, member after member, draw after draw."""
        dense, output = stacked.dense
        features, weight = _active_columns(features, dense[0])
        members, batch, width = features.shape
        per_member = -(-num_samples // members)
        rows = per_member * batch
        widths = (width, weight.shape[2])
        masks = _masks(members, rows, widths, (dense, output), features.dtype, features.device)
        h = masks[0].view(members, per_member, batch, width) * features[:, None]
        h = torch.baddbmm(dense[1], h.view(members, rows, width), weight)
        h = torch.relu(h) * masks[1]
        out = torch.baddbmm(output[1], h, output[0])
        dim = out.shape[2] // 2
        mean = out[..., :dim] * stacked.target_std + stacked.target_mean
        log_var = out[..., dim:] + 2.0 * torch.log(stacked.target_std)
        shape = (members * per_member, batch, dim)
        return mean.reshape(shape), log_var.reshape(shape)

    def _kept(self, num_samples: int, device: torch.device) -> torch.Tensor:
        """Indices of the ``K`` draws among the ``M * ceil(K / M)`` computed ones."""
        return _kept_draws(len(self.members), num_samples, device)


def _one_draw(mean: torch.Tensor, log_var: torch.Tensor) -> MCPrediction:
    """``_moments`` of a single draw (``(batch, dim)`` each) without the reductions: the
    mean itself, no epistemic variance, the aleatoric variance ``exp(log_var)``."""
    aleatoric = torch.exp(log_var)
    return MCPrediction(
        mean=mean, epistemic=torch.zeros_like(mean), aleatoric=aleatoric, total=aleatoric
    )


@functools.cache
def _kept_draws(members: int, num_samples: int, device: torch.device) -> torch.Tensor:
    """Member ``m``'s first ``K // M`` draws, and one more for the first ``K mod M`` members,
    as indices into the ``M * ceil(K / M)`` draws laid out member after member."""
    per_member = -(-num_samples // members)
    with torch.inference_mode(False), torch.no_grad():
        draw = torch.arange(per_member, device=device)
        member = torch.arange(members, device=device)
        index = member[:, None] * per_member + draw
        return index[member[:, None] + draw * members < num_samples]


def _active_columns(
    features: torch.Tensor, weight: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The features ``(M, batch, F)`` and the dense weights ``(M, F, hidden)`` restricted to
    the columns where some member's feature of some observation is not zero (after the
    trunk's last ReLU and pooling, most are zero). A zero feature adds nothing whatever its
    mask, so the result is the same and fewer masks are drawn."""
    columns = torch.nonzero((features != 0).any(1).any(0)).flatten()
    if columns.numel() == features.shape[2]:
        return features, weight
    return features.index_select(2, columns), weight.index_select(1, columns)


def _masks(
    members: int,
    rows: int,
    widths: tuple[int, ...],
    layers: tuple[tuple[torch.Tensor, ...], ...],
    dtype: torch.dtype,
    device: torch.device,
) -> list[torch.Tensor]:
    """Every member's masks of the dense dropout layers, ``(M, rows, width)`` each, from one
    uniform draw: each element by :meth:`ConcreteDropout.sample_mask`'s arithmetic with its
    member's rates."""
    sizes = [rows * width for width in widths]
    u = torch.rand(members, sum(sizes), dtype=dtype, device=device)
    masks = []
    for part, width, layer in zip(u.split(sizes, 1), widths, layers, strict=True):
        _, _, prior, temperature, keep = layer
        part = part.view(members, rows, width)
        drop_logit = prior + torch.log(part + _EPS) - torch.log(1.0 - part + _EPS)
        z = torch.sigmoid(drop_logit / temperature)
        masks.append((1.0 - z) / keep)
    return masks
