"""Exciting a plant for system identification: smooth random offsets added to chosen controls.

``ControlExcitation`` adds to each chosen channel of the control that reaches the plant a
first-order low-pass filtered Gaussian sequence (a discrete Ornstein-Uhlenbeck process) with
stationary standard deviation ``std`` and correlation time ``correlation_time``, redrawn every
``period`` from ``numpy.random.default_rng((seed, tick))``, so a run is reproducible from its
seed. A learned model needs data away from the expert's own narrow band of commands; smooth
offsets excite the dynamics (slip, yaw) without the chatter white noise would give. The sum is
clipped into ``[lower, upper]``.
"""

import math
from collections.abc import Sequence

import numpy as np
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem


class ControlExcitation(LeafSystem):
    """Input ``control`` (m) -> output ``control`` (m) plus held, filtered noise.

    Args:
        size: ``m``.
        channels: The excited channels.
        std: Stationary standard deviation of each channel's offset.
        correlation_time: The filter's time constant (s).
        period: Redraw period (s), the control period.
        lower, upper: Bounds on the output (one per channel of ``control``).
        seed: Default seed (``set_seed`` changes it per context).
    """

    def __init__(
        self,
        size: int,
        channels: Sequence[int],
        std: float,
        correlation_time: float,
        period: float,
        lower: Sequence[float],
        upper: Sequence[float],
        seed: int = 0,
    ) -> None:
        super().__init__()
        for name, value in (
            ("std", std),
            ("correlation_time", correlation_time),
            ("period", period),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ControlExcitation.{name} must be finite and > 0, got {value!r}")
        self._channels = [int(c) for c in channels]
        if any(not 0 <= c < size for c in self._channels):
            raise ValueError(f"ControlExcitation.channels must lie in [0, {size}), got {channels}")
        self._lower, self._upper = np.asarray(lower, float), np.asarray(upper, float)
        if self._lower.shape != (size,) or self._upper.shape != (size,):
            raise ValueError(f"ControlExcitation.lower and upper must have {size} entries")
        self._period = period
        self._decay = math.exp(-period / correlation_time)
        self._innovation = std * math.sqrt(1.0 - self._decay**2)
        self._input = self.DeclareVectorInputPort("control", size)
        self._seed_index = self.DeclareNumericParameter(BasicVector([float(seed)]))
        self._offset_index = self.DeclareDiscreteState(size)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._draw)
        self.DeclareVectorOutputPort("control", size, self._calc)

    def set_seed(self, context, seed: int) -> None:
        """Sets the seed of a run (the offsets start at 0)."""
        context.get_mutable_numeric_parameter(self._seed_index).SetAtIndex(0, float(seed))

    def _draw(self, context, discrete_state) -> EventStatus:
        seed = int(context.get_numeric_parameter(self._seed_index).GetAtIndex(0))
        tick = int(round(context.get_time() / self._period))
        draws = np.random.default_rng((seed, tick)).standard_normal(len(self._channels))
        offsets = discrete_state.get_mutable_vector(self._offset_index)
        for channel, draw in zip(self._channels, draws, strict=True):
            offsets.SetAtIndex(
                channel, self._decay * offsets.GetAtIndex(channel) + self._innovation * draw
            )
        return EventStatus.Succeeded()

    def _calc(self, context, output) -> None:
        value = self._input.Eval(context) + context.get_discrete_state(self._offset_index).value()
        output.SetFromVector(np.clip(value, self._lower, self._upper))


__all__ = ["ControlExcitation"]
