"""The peers' ways of choosing a switching threshold, each from data a user has before deploying.

* ``thrifty_quantile``: ThriftyDAgger (Hoque et al. 2021) sets the novelty threshold to the
  ``1 - target_rate`` quantile of the signal on held-out data, so that the learner asks for
  help on about ``target_rate`` of familiar states.
* ``split_conformal``: split conformal prediction on whole episodes: the score of a
  calibration episode is the largest signal the switch would see on it, and the threshold is
  the ``ceil((n + 1)(1 - alpha))``-th smallest of ``n`` scores, so that on a fresh episode from
  the calibration distribution the switch stays with the learner with probability at least
  ``1 - alpha`` (Vovk et al. 2005; Angelopoulos and Bates 2021).
* a fixed threshold (DropoutDAgger, Menda et al. 2017, picks one by hand), and a threshold CEM
  learned (the paper's per scenario; ``diagrams.algorithms.deployable``'s over a mixture) need no
  function here.
"""

import math

import numpy as np


def thrifty_quantile(signal: np.ndarray, target_rate: float) -> float:
    """The ``1 - target_rate`` quantile of the finite entries of ``signal``."""
    if not 0 < target_rate < 1:
        raise ValueError(f"target_rate must lie in (0, 1), got {target_rate}")
    values = np.asarray(signal, dtype=float).ravel()
    values = values[np.isfinite(values)]
    if values.size == 0:
        raise ValueError("thrifty_quantile needs at least one finite signal value")
    return float(np.quantile(values, 1.0 - target_rate))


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
