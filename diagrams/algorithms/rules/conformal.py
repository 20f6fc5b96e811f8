"""Split conformal prediction on whole episodes (Vovk et al. 2005; Angelopoulos and Bates 2021).

The score of a calibration episode is the largest signal the switch would see on it, and the
threshold is the ``ceil((n + 1)(1 - alpha))``-th smallest of ``n`` scores, so that on a fresh
episode from the calibration distribution the switch stays with the learner with probability
at least ``1 - alpha``. The calibration episodes are nominal learner-only rollouts.
"""

import dataclasses
import math

import numpy as np

from diagrams.algorithms.certification import Trials, run_trials
from diagrams.algorithms.rules.registry import Calibration, RuleInputs, register

CONFORMAL_TAG = 155921
"""Seed word of the split-conformal calibration episodes."""


def split_conformal(scores: np.ndarray, alpha: float) -> float:
    """The split-conformal threshold of episode ``scores`` at miscoverage ``alpha``.

    Returns ``inf`` when there are too few scores for the guarantee
    (``ceil((n + 1)(1 - alpha)) > n``): no finite threshold is then certified.

    Raises:
        ValueError: ``alpha`` outside (0, 1), no scores, or a nan score.
    """
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha}")
    values = np.sort(np.asarray(scores, dtype=float).ravel())
    if values.size == 0 or np.isnan(values).any():
        raise ValueError("split_conformal needs at least one score and no nan")
    rank = math.ceil((values.size + 1) * (1.0 - alpha))
    return math.inf if rank > values.size else float(values[rank - 1])


def episode_scores(traces: list, arm_times: list[float]) -> np.ndarray:
    """Each episode's largest signal from its arming time on (what the switch compares).

    Args:
        traces: Per episode ``[[time, signal], ...]`` (the ``uncertainty_trace`` probe).
        arm_times: Per episode the time from which the switch is armed (``t'``).
    """
    scores = []
    for trace, arm_time in zip(traces, arm_times, strict=True):
        values = np.asarray(trace, dtype=float).reshape(-1, 2)
        armed = values[values[:, 0] >= arm_time, 1]
        armed = np.where(np.isnan(armed), math.inf, armed)  # a nan hands over at once
        scores.append(float(np.max(armed)) if armed.size else -math.inf)
    return np.array(scores)


@dataclasses.dataclass(frozen=True)
class SplitConformal:
    """Split conformal over nominal learner-only episodes' largest signal after ``t'``."""

    name: str = "conformal"
    label: str = "split conformal"
    order: int = 40
    loop: str = "policy"
    safety_arm: bool = False

    def calibrate(self, inputs: RuleInputs) -> Calibration:
        """Runs ``config.rules.conformal_episodes`` nominal episodes on the peers' pool."""
        config, context = inputs.config, inputs.context
        rules = config.rules
        nominal = Trials(None, tuple(context.cem.disturbance_time_range), context.cem.duration)
        episodes = [
            (config.seed, CONFORMAL_TAG, episode) for episode in range(rules.conformal_episodes)
        ]
        desc = "split conformal" if context.progress else None
        outcomes = run_trials(
            context.pools(self.loop),
            nominal,
            math.inf,
            episodes,
            desc=desc,
            probes=("uncertainty_trace",),
        )
        scores = episode_scores(
            [o.uncertainty_trace for o in outcomes], [o.disturbance_time for o in outcomes]
        )
        return Calibration(split_conformal(scores, rules.conformal_alpha))


register(SplitConformal())
