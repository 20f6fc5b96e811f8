"""A switching signal from a learned classifier of the state: the peers' learned rules.

ThriftyDAgger (Hoque et al. 2021) hands over when the policy's novelty exceeds ``delta`` or a
learned risk ``Q(s, pi(s))``, the chance of failing from here under the learner, exceeds
``beta_H``, and hands back below the lower levels; SafeDAgger (Zhang and Cho 2017) hands over
when a classifier predicts that the learner's action strays from the expert's. Both are a
network of the state (and the time left) compared with a level, so one box serves them:
``LearnedRiskSignal`` outputs ``max(novelty / novelty_scale, risk / risk_scale)`` (with an
infinite ``novelty_scale``, the risk alone), so the switch's threshold 1 is both rules' levels
and its hand-back margin their lower ones.

The classifier is a ``MeanNetwork`` (``systems.learning.mean_network``) whose first output is
the logit of the risk; its inputs are ``angle_features`` of the state followed by the share of
the episode left (``(episode_end - t) / episode_end``, 1 without an end).

Ports: inputs ``state`` (n), ``control`` (m, unused: the box has the signal slot's ports) and
``uncertainty`` (3, the policy's; its total is the novelty). Outputs ``uncertainty`` (3: the
signal in every entry, nan where the policy's uncertainty is not finite) and ``signals`` (2:
the scaled novelty and the scaled risk). A numeric parameter ``episode_end`` (s).
"""

import math

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from systems.learning.mean_network import MeanNetwork
from systems.observation import angle_features


def risk_features(states: np.ndarray, times: np.ndarray, end: float, angles) -> np.ndarray:
    """The classifier's inputs: ``angle_features`` of the states and the share of the episode
    left at each time."""
    left = np.ones_like(times) if not math.isfinite(end) else (end - times) / end
    return np.column_stack([angle_features(states, angles), np.clip(left, 0.0, 1.0)])


class LearnedRiskSignal(LeafSystem):
    """``max(novelty / novelty_scale, sigmoid(classifier) / risk_scale)`` (see the module).

    Args:
        network: The classifier (its first output is the risk's logit).
        num_states: ``n``.
        num_controls: ``m``.
        angle_indices: The state's angles (the features' sines and cosines).
        risk_scale: The risk's level (``beta_H``, or SafeDAgger's 0.5).
        novelty_scale: The novelty's level (``delta``; ``inf``: the risk alone).
    """

    def __init__(
        self,
        network: MeanNetwork,
        num_states: int,
        num_controls: int,
        angle_indices,
        risk_scale: float,
        novelty_scale: float = math.inf,
    ) -> None:
        super().__init__()
        self.angle_indices = tuple(angle_indices)
        expected = num_states + len(self.angle_indices) + 1
        if network.num_inputs != expected:
            raise ValueError(
                f"LearnedRiskSignal: the classifier takes {network.num_inputs} inputs, the "
                f"features of {num_states} states with {len(self.angle_indices)} angles and the "
                f"time left are {expected}"
            )
        if not (risk_scale > 0 and novelty_scale > 0):
            raise ValueError("LearnedRiskSignal: risk_scale and novelty_scale must be > 0")
        self.network, self.risk_scale, self.novelty_scale = network, risk_scale, novelty_scale
        self._state_port = self.DeclareVectorInputPort("state", num_states)
        self.DeclareVectorInputPort("control", num_controls)
        self._uncertainty_port = self.DeclareVectorInputPort("uncertainty", 3)
        self._end_index = self.DeclareNumericParameter(BasicVector([math.inf]))
        self.DeclareVectorOutputPort("uncertainty", 3, self._calc_uncertainty)
        self.DeclareVectorOutputPort("signals", 2, self._calc_signals)

    def set_episode_end(self, context, end: float) -> None:
        """The episode's end (s; ``inf``: none), for the time-left feature."""
        if math.isnan(end) or end <= 0:
            raise ValueError(f"episode_end must be > 0 (or inf), got {end}")
        context.get_mutable_numeric_parameter(self._end_index).SetAtIndex(0, end)

    def risk(self, context) -> float:
        """The classifier's risk at this context's state and time."""
        state = np.asarray(self._state_port.Eval(context), dtype=float)
        if not np.all(np.isfinite(state)):
            return math.inf
        end = context.get_numeric_parameter(self._end_index).GetAtIndex(0)
        features = risk_features(
            state[None], np.array([context.get_time()]), end, self.angle_indices
        )
        logit = float(self.network(features[0])[0])
        return 1.0 / (1.0 + math.exp(-logit)) if logit > -700 else 0.0

    def _scaled(self, context) -> tuple[float, float]:
        policy = np.asarray(self._uncertainty_port.Eval(context), dtype=float)
        if not (np.all(np.isfinite(policy)) and np.all(policy >= 0)):
            return math.nan, math.nan
        return float(policy[0]) / self.novelty_scale, self.risk(context) / self.risk_scale

    def _calc_uncertainty(self, context, output) -> None:
        novelty, risk = self._scaled(context)
        signal = math.nan if math.isnan(novelty) else max(novelty, risk)
        output.SetFromVector([signal, signal, signal])

    def _calc_signals(self, context, output) -> None:
        output.SetFromVector(list(self._scaled(context)))
