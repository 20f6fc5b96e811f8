"""Model predictive shielding (Bastani et al. 2021) on the point forecast: the learner keeps
control while its forecast through the expert's model keeps clear of the limits (risk at most
1: the forecast touches no limit), with no tube for model mismatch; hand-back as the study's;
armed from t = 0."""

import dataclasses

from diagrams.algorithms.rules.registry import Calibration, RuleInputs, register

SHIELD_THRESHOLD = 1.0
"""The forecast's risk at which it touches a limit."""


@dataclasses.dataclass(frozen=True)
class PointForecastShield:
    """The forecast without its tube, at the limit itself."""

    name: str = "shielding"
    label: str = "shielding, no tube (MPS)"
    order: int = 55
    loop: str = "point_forecast"
    safety_arm: bool = False

    def calibrate(self, inputs: RuleInputs) -> Calibration:
        """Threshold 1, armed from the start."""
        return Calibration(SHIELD_THRESHOLD, armed_from_start=True)


register(PointForecastShield())
