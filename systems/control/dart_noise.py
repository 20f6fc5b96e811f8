"""Disturbance systems: DART-style control noise for demonstrations.

``DartNoise`` adds zero-mean Gaussian noise, redrawn every control period from its own seeded
generator, to the control that reaches the plant, while the expert's own command stays the
label. Executing perturbed controls makes the demonstrations visit the states a slightly wrong
learner would reach, and shows how the expert recovers from them (Laskey et al. 2017, DART).
"""

import math

import numpy as np
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem


class DartNoise(LeafSystem):
    """Input ``control`` (m) -> output ``control`` (m) plus noise held over each period.

    Numeric parameters of the context: ``[noise_std, seed]``. The draw at tick ``k`` of an
    episode is ``N(0, noise_std^2)`` per control from ``numpy.random.default_rng((seed, k))``,
    times that control's ``scale`` (its units per unit of ``noise_std``), so a rollout is
    reproducible from its seed whatever else runs in the process. The sum is clipped to
    ``+-force_limit``; a non-finite sum becomes 0 (the actuator's safe state).

    Args:
        period: Noise redraw period (s), the control period.
        noise_std: Default noise standard deviation (in units of ``scale``).
        force_limit: Bound on each output control.
        scale: Per control, the noise's standard deviation at ``noise_std = 1`` (its length
            is the control's size; default one control of scale 1).
    """

    def __init__(
        self,
        period: float = 0.02,
        noise_std: float = 0.0,
        force_limit: float = 10.0,
        scale: tuple[float, ...] = (1.0,),
    ):
        super().__init__()
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"period must be finite and > 0, got {period}")
        if not (math.isfinite(noise_std) and noise_std >= 0):
            raise ValueError(f"noise_std must be finite and >= 0, got {noise_std}")
        self._scale = np.asarray(scale, dtype=float).reshape(-1)
        if self._scale.size == 0 or not np.all(np.isfinite(self._scale) & (self._scale >= 0)):
            raise ValueError(f"scale must be one finite value >= 0 per control, got {scale}")
        size = self._scale.size
        self._period = period
        self._force_limit = force_limit
        self._input = self.DeclareVectorInputPort("control", size)
        self._parameter_index = self.DeclareNumericParameter(BasicVector([noise_std, 0.0]))
        self._noise_index = self.DeclareDiscreteState(size)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._draw)
        self.DeclareVectorOutputPort("control", size, self._calc)

    def set_noise(self, context, noise_std: float, seed: int) -> None:
        """Sets the noise level and seed of an episode."""
        if not (math.isfinite(noise_std) and noise_std >= 0):
            raise ValueError(f"noise_std must be finite and >= 0, got {noise_std}")
        context.get_mutable_numeric_parameter(self._parameter_index).SetFromVector(
            [noise_std, float(seed)]
        )

    def _draw(self, context, discrete_state) -> EventStatus:
        noise_std, seed = context.get_numeric_parameter(self._parameter_index).value()
        tick = int(round(context.get_time() / self._period))
        draws = np.random.default_rng((int(seed), tick)).normal(0.0, noise_std, self._scale.size)
        discrete_state.get_mutable_vector(self._noise_index).SetFromVector(draws * self._scale)
        return EventStatus.Succeeded()

    def _calc(self, context, output) -> None:
        value = self._input.Eval(context) + context.get_discrete_state(self._noise_index).value()
        value = np.where(np.isfinite(value), value, 0.0)  # never a non-finite control on
        output.SetFromVector(np.clip(value, -self._force_limit, self._force_limit))
