"""LazyDAgger's rule (Hoque et al. 2021): the policy's novelty with hysteresis. The expert
takes over when the signal exceeds ThriftyDAgger's held-out quantile and hands back once it
has stayed at the stricter level (``DeployableConfig.hand_back``) for the dwell time; armed
from t = 0."""

import dataclasses

from diagrams.algorithms.rules.registry import Calibration, RuleInputs, register
from diagrams.algorithms.rules.thrifty import thrifty_quantile


@dataclasses.dataclass(frozen=True)
class LazyHandBack:
    """The held-out quantile of the policy's uncertainty, with hand-back."""

    name: str = "lazy"
    label: str = "quantile, hand-back (LazyDAgger)"
    order: int = 35
    loop: str = "policy_hand_back"
    safety_arm: bool = False

    def calibrate(self, inputs: RuleInputs) -> Calibration:
        """``thrifty_quantile`` of the held-out signal, armed from the start."""
        rate = inputs.config.rules.thrifty_target_rate
        threshold = thrifty_quantile(inputs.context.heldout_signal, rate)
        return Calibration(threshold, armed_from_start=True)


register(LazyHandBack())
