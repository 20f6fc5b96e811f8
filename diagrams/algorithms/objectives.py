"""What CEM maximises over a threshold's rollouts: the paper's reward or a safety constraint.

An objective maps one rollout's outcome (``RolloutOutcome.to_dict()``) to the number CEM
averages and ranks (``diagrams.algorithms.cem`` reads it as ``reward``):

* ``paper``: Algorithm 2's reward, +1 per learner step after ``t'`` plus ``T`` steps on
  success. A threshold that fails 10% of the time earns about 90% of a safe one's success bonus
  plus more learner steps, so the optimum sits on the failure edge by construction.
* ``constrained``: the learner's share after ``t'`` minus ``1 / tolerance`` per failure, the
  Lagrangian of "maximise the learner's share subject to a failure rate at most
  ``tolerance``" with the multiplier fixed so that the constraint binds: a share is at most 1,
  so any threshold whose failure rate exceeds ``tolerance`` scores below 0, the score of the
  expert alone (share 0, no failure), and one failure outweighs everything the learner can gain
  in ``1 / tolerance`` episodes.
"""

import dataclasses
import math
from collections.abc import Callable

OBJECTIVES = ("paper", "constrained")
"""Names ``ObjectiveConfig.name`` accepts."""


@dataclasses.dataclass
class ObjectiveConfig:
    """Which objective CEM maximises.

    Attributes:
        name: ``paper`` (Algorithm 2's reward) or ``constrained`` (share minus a failure
            penalty of ``1 / tolerance``).
        tolerance: The failure rate the constrained objective accepts (0.02: two failures in a
            hundred episodes cost as much as the learner can earn in all of them).
    """

    name: str = "paper"  # the paper's reproduction
    tolerance: float = 0.02  # success at most two points below the expert's

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        if self.name not in OBJECTIVES:
            raise ValueError(f"ObjectiveConfig.name must be one of {OBJECTIVES}, got {self.name!r}")
        if not (math.isfinite(self.tolerance) and 0 < self.tolerance < 1):
            raise ValueError(f"ObjectiveConfig.tolerance must lie in (0, 1), got {self.tolerance}")


Objective = Callable[[dict], float]
"""``objective(outcome) -> value`` for one rollout's outcome dict."""


def paper_objective(outcome: dict) -> float:
    """Algorithm 2's reward, as the rollout computed it."""
    return float(outcome["reward"])


def constrained_objective(tolerance: float) -> Objective:
    """``learner_share - failure / tolerance`` (see the module's docstring)."""
    if not 0 < tolerance < 1:
        raise ValueError(f"tolerance must lie in (0, 1), got {tolerance}")
    penalty = 1.0 / tolerance

    def objective(outcome: dict) -> float:
        return float(outcome["learner_share"]) - (0.0 if outcome["success"] else penalty)

    return objective


def make_objective(config: ObjectiveConfig) -> Objective:
    """The objective ``config`` names (validated)."""
    config.validate()
    if config.name == "paper":
        return paper_objective
    return constrained_objective(config.tolerance)
