"""DropoutDAgger's rule (Menda et al. 2017): a threshold picked by hand, the same everywhere."""

import dataclasses

from diagrams.algorithms.rules.registry import Calibration, RuleInputs, register


@dataclasses.dataclass(frozen=True)
class FixedThreshold:
    """``config.rules.fixed_threshold`` on every family."""

    name: str = "fixed"
    label: str = "fixed (DropoutDAgger)"
    order: int = 20
    loop: str = "policy"
    safety_arm: bool = False

    def calibrate(self, inputs: RuleInputs) -> Calibration:
        """The configured threshold."""
        return Calibration(inputs.config.rules.fixed_threshold)


register(FixedThreshold())
