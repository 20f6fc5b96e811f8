"""The learned Bayesian policy as a Drake LeafSystem.

``BayesianPolicy`` wraps a torch model that maps an observation batch to ``(mean, log_var)``
(e.g. ``networks.NormalizedPolicy`` around a ``BayesianMLP``). At the control rate a periodic
discrete update draws ``K`` Monte-Carlo dropout samples in one batched forward pass
(``networks.mc_predict``, dropout sampling on, ``torch.inference_mode``; or a camera policy's
fast scheme, or its deterministic pass: ``PolicyConfig.sampling``) and stores

* ``control``: the predictive mean of each of its ``num_controls`` controls, clipped to the
  force limit;
* ``uncertainty``: ``[total, epistemic, aleatoric]`` predictive variance of the control, or
  (``PolicyConfig.uncertainty_of = "state"``, for a perception-control model) of the state the
  perception reads from the images, summed over its features in units of their training
  standard deviations, or (``"novelty"``, with the fast scheme and a fitted
  ``FeatureNovelty``) how far the perception's trunk features lie from its training frames'
  (total and epistemic; aleatoric 0).

A vector control's variances are reduced to the switch's scalars by summing them in the units
its ``PolicyConfig.control_scale`` declares: ``sum_i var_i / control_scale_i ** 2`` for each of
total, epistemic and aleatoric (one control of scale 1, the cart-pole's force: its variance in
N^2).

An optional ``enable`` input (the switch's ``learner_enable``) stops the sampling once the
expert has taken over: the learner's compute is saved as the expert's is while the learner
drives. A non-finite observation (or a non-finite network output) stores ``control = nan`` and
``uncertainty = +inf``: the ``UncertaintySwitch`` then hands control to the expert, so the
non-finite value never reaches the plant.

Randomness: the dropout masks come from torch's generator, re-seeded from the ``seed``
numeric parameter by an initialization event, so a rollout is reproducible from its seed.

A task's state observation (``systems.observation.StateFeatureObservation``) or a camera stack
feeds its ``observation`` input.
"""

import dataclasses
import functools
import math
import time

import numpy as np
import torch
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from systems.learning import (
    MCPrediction,
    MonteCarloDropout,
    NormalizedPolicy,
    mc_predict,
    mc_predict_head,
    mean_predict,
)
from systems.learning.perception_sampling import stacked_sampler
from systems.learning.protocols import StateEstimate, TrunkAndHead

SAMPLING_SCHEMES = {"full": mc_predict, "head": mc_predict_head, "mean": mean_predict}
"""The schemes ``PolicyConfig.sampling`` selects: two Monte-Carlo ones and the deterministic
pass."""

TRUNK_AND_HEAD_SCHEMES = ("head", "mean")
"""The schemes that split the model into a convolutional trunk and a dense head."""


def _bound_scheme(sampling: str, model: torch.nn.Module, reference: bool = False):
    """``SAMPLING_SCHEMES[sampling]`` bound to ``model``: ``(x, num_samples) -> MCPrediction``
    (the full scheme looks the model's layers up once, not at every decision). The head and
    mean schemes run a camera policy's perception members side by side
    (:class:`StackedPerceptionSampler`) where the model allows it, unless ``reference``."""
    if sampling == "full":
        return MonteCarloDropout(model)
    stacked = None if reference else stacked_sampler(model)
    if stacked is not None:
        return stacked.mean if sampling == "mean" else stacked
    return functools.partial(SAMPLING_SCHEMES[sampling], model)


UNCERTAINTY_SOURCES = ("control", "state", "novelty")
"""What ``PolicyConfig.uncertainty_of`` may name: the force, the perception's state estimate, or
the novelty of the perception's trunk features."""


def _in_units(variance: torch.Tensor, scale: tuple[float, ...] | None) -> torch.Tensor:
    """``(batch, m)`` variances summed over the controls in units of ``scale`` (``None``:
    each control's own units)."""
    if scale is not None:
        variance = variance / torch.tensor(scale, dtype=variance.dtype) ** 2
    return variance.sum(1)


def uncertainty_columns(
    prediction: MCPrediction,
    uncertainty_of: str = "control",
    control_scale: tuple[float, ...] | None = None,
) -> np.ndarray:
    """The ``(batch, 3)`` ``[total, epistemic, aleatoric]`` a :class:`BayesianPolicy` reports.

    Args:
        prediction: Monte-Carlo moments (``mc_predict`` or ``mc_predict_head``).
        uncertainty_of: ``"control"``: the controls' variances, summed in the units of
            ``control_scale`` (N^2 for the cart-pole's force); ``"state"``: the state
            estimate's (``prediction.state``), summed over its features in units of their
            training standard deviations (dimensionless); ``"novelty"``: the trunk features'
            novelty (``prediction.novelty``, :class:`FeatureNovelty`, about 1 on frames like
            the training ones) as total and epistemic, with no aleatoric part.
        control_scale: Per control, the unit of its variance in the sum (``None``: 1 each).

    Raises:
        ValueError: For an unknown ``uncertainty_of``, ``"state"`` without a state or
            ``"novelty"`` without a novelty.
    """
    if uncertainty_of == "control":
        variances = (prediction.total, prediction.epistemic, prediction.aleatoric)
        moments = [_in_units(variance, control_scale) for variance in variances]
    elif uncertainty_of == "state":
        if prediction.state is None:
            raise ValueError(
                "uncertainty_of 'state' needs a model with a state estimate "
                "(forward_with_state, e.g. PerceptionControlPolicy)"
            )
        state = prediction.state
        moments = [state.total.sum(1), state.epistemic.sum(1), state.aleatoric.sum(1)]
    elif uncertainty_of == "novelty":
        if prediction.novelty is None:
            raise ValueError(
                "uncertainty_of 'novelty' needs a model with a fitted novelty "
                "(PerceptionControlPolicy.set_novelty) and the 'head' or 'mean' scheme"
            )
        novelty = prediction.novelty
        moments = [novelty, novelty, torch.zeros_like(novelty)]
    else:
        raise ValueError(
            f"uncertainty_of must be one of {UNCERTAINTY_SOURCES}, got {uncertainty_of!r}"
        )
    return torch.stack(moments, dim=1).double().numpy()


@dataclasses.dataclass
class PolicyConfig:
    """Settings of the Bayesian policy system.

    Attributes:
        period: Decision period (s).
        num_samples: Monte-Carlo dropout samples ``K`` per decision (unused by ``"mean"``).
        force_limit: The mean is clipped to ``+-force_limit`` (N).
        seed: Default seed of the dropout masks (a context parameter).
        sampling: ``"full"``: MC dropout over every layer, ``K`` whole forward passes
            (``networks.mc_predict``); ``"head"``: the convolutional trunk once,
            deterministically, and MC over the dropout head only (``networks.mc_predict_head``,
            for ``DropoutVGG``-like models with ``features`` and ``head``); ``"mean"``: the
            trunk and the head once each with every dropout off (``networks.mean_predict``:
            the mean approximation of MC dropout, a perception ensemble's mixture moments),
            nothing sampled, so its epistemic variances are 0: with ``uncertainty_of =
            "novelty"``, or ``"state"`` (the perception's own variance, an ensemble's members'
            disagreement included, as the total and aleatoric parts), not ``"control"``.
        uncertainty_of: ``"control"``: the ``uncertainty`` port holds the force's variances
            (the paper's); ``"state"``: the variances of the state estimate of a
            perception-control model (``forward_with_state``), summed over its features in
            units of their training standard deviations (see ``uncertainty_columns``);
            ``"novelty"``: the novelty of the perception's trunk features (a fitted
            :class:`FeatureNovelty`, ``"head"`` sampling).
        control_scale: Per control of the policy, the unit its variance is counted in when
            a vector control's variances are summed into the ``uncertainty`` port (empty: 1
            for every control).
    """

    period: float = 0.02  # 50 Hz, the expert's rate
    num_samples: int = 50  # K: the epistemic variance's relative error is ~sqrt(2/K) = 20%
    force_limit: float = 10.0  # Gym force_mag
    seed: int = 0  # one seed per rollout makes the masks reproducible
    sampling: str = "full"  # the paper's MC dropout; "head" is the fast scheme for images
    uncertainty_of: str = "control"  # the force's predictive variance, as in the paper
    control_scale: list[float] = dataclasses.field(default_factory=list)  # one control, N

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        if not (math.isfinite(self.period) and self.period > 0):
            raise ValueError(f"PolicyConfig.period must be finite and > 0, got {self.period}")
        if int(self.num_samples) != self.num_samples or self.num_samples < 1:
            raise ValueError(
                f"PolicyConfig.num_samples must be an integer >= 1, got {self.num_samples}"
            )
        if not (math.isfinite(self.force_limit) and self.force_limit > 0):
            raise ValueError("PolicyConfig.force_limit must be finite and > 0")
        if self.uncertainty_of not in UNCERTAINTY_SOURCES:
            raise ValueError(
                f"PolicyConfig.uncertainty_of must be one of {UNCERTAINTY_SOURCES}, "
                f"got {self.uncertainty_of!r}"
            )
        for index, scale in enumerate(self.control_scale):
            if not (math.isfinite(scale) and scale > 0):
                raise ValueError(
                    f"PolicyConfig.control_scale[{index}] must be finite and > 0, got {scale}"
                )
        if self.sampling not in SAMPLING_SCHEMES:
            raise ValueError(
                f"PolicyConfig.sampling must be one of {sorted(SAMPLING_SCHEMES)}, "
                f"got {self.sampling!r}"
            )
        if self.sampling == "mean" and self.uncertainty_of == "control":
            raise ValueError(
                "PolicyConfig.sampling 'mean' samples nothing, so the force has no epistemic "
                "variance: it needs uncertainty_of 'novelty' or 'state' (or sampling 'head' or "
                "'full' for the force's)"
            )


def _controls(prediction: MCPrediction, count: int) -> MCPrediction:
    """``prediction`` with only its first ``count`` outputs (a model may predict more, e.g. a
    perception model's state estimate beside the force)."""
    return dataclasses.replace(
        prediction,
        mean=prediction.mean[:, :count],
        total=prediction.total[:, :count],
        epistemic=prediction.epistemic[:, :count],
        aleatoric=prediction.aleatoric[:, :count],
    )


def _has_trunk_and_head(model: torch.nn.Module) -> bool:
    core = model.core if isinstance(model, NormalizedPolicy) else model
    return isinstance(core, TrunkAndHead)


class BayesianPolicy(LeafSystem):
    """MC-dropout policy: input ``observation``; outputs ``control`` (``num_controls``) and
    ``uncertainty`` (3).

    Args:
        model: A torch module mapping ``(batch, *observation_shape)`` to ``(mean, log_var)`` of
            shape ``(batch, num_controls)`` (the cart-pole: newtons and log newtons squared).
        observation_size: Length of the (flattened) observation vector.
        config: Rate, sample count, force limit, default seed, the controls' units.
        observation_shape: Shape the flat observation is reshaped to before the network
            (default ``(observation_size,)``; an image stack passes e.g. ``(frames, H, W)``).
        num_controls: The controls the model supplies (e.g. the rally car's steering: 1 of the
            car's 2).
        reference_sampling: The fast scheme member after member (``mc_predict_head``) even
            where the members can run side by side: the reference the stacked pass is
            compared with (the same estimator; other random numbers).
    """

    def __init__(
        self,
        model: torch.nn.Module,
        observation_size: int,
        config: PolicyConfig | None = None,
        observation_shape: tuple[int, ...] | None = None,
        num_controls: int = 1,
        reference_sampling: bool = False,
    ) -> None:
        super().__init__()
        self.config = PolicyConfig() if config is None else config
        self.config.validate()
        if not (isinstance(num_controls, int) and num_controls >= 1):
            raise ValueError(f"num_controls must be an integer >= 1, got {num_controls!r}")
        scale = self.config.control_scale
        if scale and len(scale) != num_controls:
            raise ValueError(
                f"PolicyConfig.control_scale has {len(scale)} entries for {num_controls} "
                "controls (one per control, or none)"
            )
        self.num_controls = num_controls
        self._scale = tuple(float(s) for s in scale) if scale else None
        self.model = model
        self.model.eval()
        self._predict = _bound_scheme(self.config.sampling, model, reference_sampling)
        if self.config.sampling in TRUNK_AND_HEAD_SCHEMES and not _has_trunk_and_head(model):
            raise ValueError(
                f"PolicyConfig.sampling {self.config.sampling!r} needs a model with a "
                f"convolutional trunk and a dropout head (features, head), got "
                f"{type(model).__name__}"
            )
        if self.config.uncertainty_of == "state" and not isinstance(model, StateEstimate):
            raise ValueError(
                "PolicyConfig.uncertainty_of 'state' needs a model with a state estimate "
                f"(forward_with_state, e.g. PerceptionControlPolicy), got {type(model).__name__}"
            )
        if self.config.uncertainty_of == "novelty" and (
            getattr(model, "novelty", None) is None
            or self.config.sampling not in TRUNK_AND_HEAD_SCHEMES
        ):
            raise ValueError(
                "PolicyConfig.uncertainty_of 'novelty' needs the 'head' or 'mean' scheme and a "
                "model with a fitted novelty (PerceptionControlPolicy.set_novelty), got "
                f"sampling {self.config.sampling!r} and {type(model).__name__}"
            )
        self.observation_shape = (
            (observation_size,) if observation_shape is None else tuple(observation_shape)
        )
        if int(np.prod(self.observation_shape)) != observation_size:
            raise ValueError(
                f"observation_shape {self.observation_shape} does not hold "
                f"{observation_size} values"
            )
        self.decision_ms: list[float] = []
        self._observation_port = self.DeclareVectorInputPort("observation", observation_size)
        self._enable_port = self.DeclareVectorInputPort("enable", 1)
        self._seed_index = self.DeclareNumericParameter(BasicVector([float(self.config.seed)]))
        self._control_index = self.DeclareDiscreteState(num_controls)
        self._uncertainty_index = self.DeclareDiscreteState(3)
        self.DeclareStateOutputPort("control", self._control_index)
        self.DeclareStateOutputPort("uncertainty", self._uncertainty_index)
        self.DeclarePeriodicDiscreteUpdateEvent(self.config.period, 0.0, self._update)
        self.DeclareInitializationDiscreteUpdateEvent(self._seed_masks)

    def get_observation_input_port(self):
        """The observation input port."""
        return self._observation_port

    def set_seed(self, context, seed: int) -> None:
        """Sets the dropout-mask seed used when the Simulator initialises ``context``."""
        context.get_mutable_numeric_parameter(self._seed_index).SetAtIndex(0, float(seed))

    def predict(self, observation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One decision outside a simulation: (clipped mean controls ``(num_controls,)``,
        ``[total, epi, alea]``) (of the controls or the state estimate:
        ``PolicyConfig.uncertainty_of``).

        Returns ``(nan, [inf, inf, inf])`` for a non-finite observation or mean; a variance
        that overflows is reported as ``inf``.
        """
        failed = np.full(self.num_controls, math.nan), np.full(3, math.inf)
        observation = np.asarray(observation, dtype=np.float64).reshape(-1)
        # Non-finite, or beyond float32 (the network's type): no decision can come of it.
        if not np.all(np.abs(observation) <= np.finfo(np.float32).max):
            return failed
        observation = observation.astype(np.float32)
        batch = torch.from_numpy(observation).reshape((1,) + self.observation_shape)
        prediction = self._predict(batch, int(self.config.num_samples))
        mean = prediction.mean[0, : self.num_controls].double().numpy()
        if mean.size != self.num_controls:
            raise ValueError(
                f"the model predicts {mean.size} controls, the policy declares {self.num_controls}"
            )
        uncertainty = uncertainty_columns(
            _controls(prediction, self.num_controls), self.config.uncertainty_of, self._scale
        )[0]
        if not np.all(np.isfinite(mean)):
            return failed
        uncertainty[~np.isfinite(uncertainty)] = math.inf  # an overflowing variance is huge
        limit = self.config.force_limit
        return np.clip(mean, -limit, limit), uncertainty

    def _seed_masks(self, context, discrete_state) -> EventStatus:
        torch.manual_seed(int(context.get_numeric_parameter(self._seed_index).GetAtIndex(0)))
        return EventStatus.Succeeded()

    def get_enable_input_port(self):
        """Optional: while connected and < 0.5 the policy idles (outputs held, no sampling)."""
        return self._enable_port

    def _update(self, context, discrete_state) -> EventStatus:
        if self._enable_port.HasValue(context) and self._enable_port.Eval(context)[0] < 0.5:
            return EventStatus.Succeeded()
        start = time.perf_counter()
        control, uncertainty = self.predict(self._observation_port.Eval(context))
        discrete_state.get_mutable_vector(self._control_index).SetFromVector(control)
        discrete_state.get_mutable_vector(self._uncertainty_index).SetFromVector(uncertainty)
        self.decision_ms.append((time.perf_counter() - start) * 1e3)
        return EventStatus.Succeeded()
