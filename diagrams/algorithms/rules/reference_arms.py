"""The two reference arms every comparison needs: the expert alone (threshold 0, armed from
t = 0: it drives every tick) and the learner alone (an infinite threshold: it never hands
over)."""

import dataclasses
import math

from diagrams.algorithms.rules.registry import Calibration, RuleInputs, register


@dataclasses.dataclass(frozen=True)
class ExpertOnly:
    """The expert drives from t = 0."""

    name: str = "expert_only"
    label: str = "expert only"
    order: int = 0
    loop: str = "policy"
    safety_arm: bool = True

    def calibrate(self, inputs: RuleInputs) -> Calibration:
        """Threshold 0, armed from the start."""
        return Calibration(0.0, armed_from_start=True)


@dataclasses.dataclass(frozen=True)
class LearnerOnly:
    """The learner drives throughout."""

    name: str = "learner_only"
    label: str = "learner only"
    order: int = 10
    loop: str = "policy"
    safety_arm: bool = True  # its outcomes are the oracle of every arm

    def calibrate(self, inputs: RuleInputs) -> Calibration:
        """An infinite threshold."""
        return Calibration(math.inf)


register(ExpertOnly())
register(LearnerOnly())
