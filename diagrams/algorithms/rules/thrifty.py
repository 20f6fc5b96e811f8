"""ThriftyDAgger's novelty rule (Hoque et al. 2021): the threshold is the ``1 - target_rate``
quantile of the signal on held-out data, so that the learner asks for help on about
``target_rate`` of familiar states."""

import dataclasses

import numpy as np

from diagrams.algorithms.rules.registry import Calibration, RuleInputs, register


def thrifty_quantile(signal: np.ndarray, target_rate: float) -> float:
    """The ``1 - target_rate`` quantile of the finite entries of ``signal``."""
    if not 0 < target_rate < 1:
        raise ValueError(f"target_rate must lie in (0, 1), got {target_rate}")
    values = np.asarray(signal, dtype=float).ravel()
    values = values[np.isfinite(values)]
    if values.size == 0:
        raise ValueError("thrifty_quantile needs at least one finite signal value")
    return float(np.quantile(values, 1.0 - target_rate))


@dataclasses.dataclass(frozen=True)
class ThriftyQuantile:
    """The quantile of the policy's uncertainty on held-out demonstrations."""

    name: str = "thrifty"
    label: str = "quantile (ThriftyDAgger)"
    order: int = 30
    loop: str = "policy"
    safety_arm: bool = False

    def calibrate(self, inputs: RuleInputs) -> Calibration:
        """``thrifty_quantile`` of the held-out signal at ``config.rules.thrifty_target_rate``."""
        rate = inputs.config.rules.thrifty_target_rate
        return Calibration(thrifty_quantile(inputs.context.heldout_signal, rate))


register(ThriftyQuantile())
