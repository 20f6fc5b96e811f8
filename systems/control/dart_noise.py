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
    """Input ``control`` (1) -> output ``control`` (1) plus noise held over each period.

    Numeric parameters of the context: ``[noise_std, seed]``. The draw at tick ``k`` of an
    episode is ``N(0, noise_std^2)`` from ``numpy.random.default_rng((seed, k))``, so a rollout
    is reproducible from its seed whatever else runs in the process. The sum is clipped to
    ``+-force_limit``.

    Args:
        period: Noise redraw period (s), the control period.
        noise_std: Default noise standard deviation (N).
        force_limit: Bound on the output (N).
    """

    def __init__(self, period: float = 0.02, noise_std: float = 0.0, force_limit: float = 10.0):
        super().__init__()
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"period must be finite and > 0, got {period}")
        if not (math.isfinite(noise_std) and noise_std >= 0):
            raise ValueError(f"noise_std must be finite and >= 0, got {noise_std}")
        self._period = period
        self._force_limit = force_limit
        self._input = self.DeclareVectorInputPort("control", 1)
        self._parameter_index = self.DeclareNumericParameter(BasicVector([noise_std, 0.0]))
        self._noise_index = self.DeclareDiscreteState(1)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._draw)
        self.DeclareVectorOutputPort("control", 1, self._calc)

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
        noise = np.random.default_rng((int(seed), tick)).normal(0.0, noise_std)
        discrete_state.get_mutable_vector(self._noise_index).SetAtIndex(0, noise)
        return EventStatus.Succeeded()

    def _calc(self, context, output) -> None:
        value = self._input.Eval(context)[0] + context.get_discrete_state(self._noise_index)[0]
        if not math.isfinite(value):  # never on to the plant: no force, the actuator's safe state
            value = 0.0
        output.SetAtIndex(0, min(max(value, -self._force_limit), self._force_limit))
