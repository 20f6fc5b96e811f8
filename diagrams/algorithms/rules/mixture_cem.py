"""CEM over the mixture of families, and its certified choice (the project's deployable
switch): both run in the study's switch loop (``DeployableConfig.switch_loop``: by default the
forecast's risk in its residual tube, with hand-back), armed from t = 0, since a deployed
switch does not know when a disturbance comes."""

import dataclasses

from diagrams.algorithms.rules.registry import SWITCH_LOOP, Calibration, RuleInputs, register


@dataclasses.dataclass(frozen=True)
class MixtureCem:
    """The threshold CEM learned over the mixture, uncertified."""

    name: str = "mixture_cem"
    label: str = "mixture CEM"
    order: int = 60
    loop: str = SWITCH_LOOP
    safety_arm: bool = False

    def calibrate(self, inputs: RuleInputs) -> Calibration:
        """The learned threshold, armed from the start."""
        return Calibration(inputs.learned_threshold, armed_from_start=True)


@dataclasses.dataclass(frozen=True)
class CertifiedMixtureCem:
    """Learn then Test's choice on the ladder round the learned threshold; where nothing is
    certified, the expert alone (armed from t = 0)."""

    name: str = "deployable"
    label: str = "mixture CEM, certified (ours)"
    order: int = 70
    loop: str = SWITCH_LOOP
    safety_arm: bool = True

    def calibrate(self, inputs: RuleInputs) -> Calibration:
        """The certificate's chosen threshold (0 where it falls back), armed from the start."""
        return Calibration(inputs.certification["chosen_threshold"], armed_from_start=True)


register(MixtureCem())
register(CertifiedMixtureCem())
