"""CEM over the mixture of families, and its certified choice (the project's deployable
switch): both compare the study's signal box (the policy's uncertainty combined with the
expert model's surprise)."""

import dataclasses

from diagrams.algorithms.rules.registry import Calibration, RuleInputs, register


@dataclasses.dataclass(frozen=True)
class MixtureCem:
    """The threshold CEM learned over the mixture, uncertified."""

    name: str = "mixture_cem"
    label: str = "mixture CEM"
    order: int = 60
    uses_signal: bool = True
    safety_arm: bool = False

    def calibrate(self, inputs: RuleInputs) -> Calibration:
        """The learned threshold."""
        return Calibration(inputs.learned_threshold)


@dataclasses.dataclass(frozen=True)
class CertifiedMixtureCem:
    """Learn then Test's choice on the ladder round the learned threshold; where nothing is
    certified, the expert alone (armed from t = 0)."""

    name: str = "deployable"
    label: str = "mixture CEM, certified (ours)"
    order: int = 70
    uses_signal: bool = True
    safety_arm: bool = True

    def calibrate(self, inputs: RuleInputs) -> Calibration:
        """The certificate's chosen threshold."""
        certification = inputs.certification
        return Calibration(
            certification["chosen_threshold"], armed_from_start=certification["falls_back"]
        )


register(MixtureCem())
register(CertifiedMixtureCem())
