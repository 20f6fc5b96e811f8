"""The paper's rule (its Algorithm 2): the threshold CEM learned for each scenario on its own.
A family the paper's study learned keeps its own threshold; any other family gets the median
of them (no scenario was learned for that disturbance)."""

import dataclasses
from collections.abc import Mapping

import numpy as np

from diagrams.algorithms.rules.registry import Calibration, RuleInputs, register


def paper_threshold(label: str, paper: Mapping[str, float]) -> tuple[float, bool]:
    """The paper's threshold for ``label``: its own scenario's, else the median of all of
    them. ``(threshold, had_its_own)``."""
    if label in paper:
        return float(paper[label]), True
    return float(np.median(list(paper.values()))), False


@dataclasses.dataclass(frozen=True)
class PaperCem:
    """The per-scenario CEM thresholds of the job's paper study."""

    name: str = "paper_cem"
    label: str = "per-scenario CEM (paper)"
    order: int = 50
    loop: str = "policy"
    safety_arm: bool = False

    def calibrate(self, inputs: RuleInputs) -> Calibration:
        """One threshold per family (``paper_threshold``), noted as its own or borrowed."""
        paper = inputs.context.paper_thresholds
        chosen = {f.label: paper_threshold(f.label, paper) for f in inputs.config.families}
        return Calibration(
            None,
            family_thresholds={label: threshold for label, (threshold, _) in chosen.items()},
            family_notes={
                label: {"paper_threshold_is_its_own": own} for label, (_, own) in chosen.items()
            },
        )


register(PaperCem())
