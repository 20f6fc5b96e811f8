"""ThriftyDAgger in full (Hoque et al. 2021): the expert takes over when the policy's novelty
exceeds ``delta`` or a learned risk ``Q(s, pi(s))``, the discounted chance of failing from here
under the learner, exceeds ``beta_H``, and hands back once both are at the study's hand-back
level below them for its dwell (ThriftyDAgger's ``beta_R``). ``Q`` is fitted to Monte-Carlo
targets on the job's own learner-alone rollouts of the mixture
(``diagrams.algorithms.learned_risk``). As ThriftyDAgger sets its levels from the states the
robot visits, ``delta`` is the ``1 - target_rate`` quantile of the policy's uncertainty over the
states of those rollouts and ``beta_H`` that quantile of the risk on the states of the ones that
succeeded. Armed from t = 0."""

import dataclasses
from pathlib import Path

import numpy as np

from diagrams.algorithms.certification import Trials
from diagrams.algorithms.learned_risk import (
    failure_labels,
    fit_classifier,
    learner_visits,
    save_signal,
    visit_features,
)
from diagrams.algorithms.rules.registry import Calibration, RuleInputs, register
from diagrams.algorithms.rules.thrifty import thrifty_quantile

RISK_TAG = 611953
"""Seed word of the rollouts the risk is fitted on."""


def _probability(network, features: np.ndarray) -> np.ndarray:
    logits = np.array([network(row)[0] for row in features])
    return 1.0 / (1.0 + np.exp(-np.clip(logits, -700, 700)))


@dataclasses.dataclass(frozen=True)
class ThriftyRisk:
    """Novelty or learned risk, with hand-back."""

    name: str = "thrifty_risk"
    label: str = "novelty + risk Q (ThriftyDAgger)"
    order: int = 32
    loop: str = "learned_risk"
    safety_arm: bool = False

    def calibrate(self, inputs: RuleInputs) -> Calibration:
        """Fits ``Q``, sets its levels and saves them for the ``learned_risk`` loop."""
        config, context = inputs.config, inputs.context
        settings = config.rules
        window = tuple(context.cem.disturbance_time_range)
        trials = Trials(config.mixture(context.expert_knows), window, context.cem.duration)
        seeds = [(config.seed, RISK_TAG, i) for i in range(settings.risk_episodes)]
        outcomes = learner_visits(
            context.pools("policy"), trials, seeds, ("trajectory", "uncertainty_trace")
        )
        features, times, _, successes = visit_features(outcomes, context.cem.duration)
        period = float(np.median(np.diff(times[0])))
        labels = [
            failure_labels(t, not ok, settings.risk_discount, period)
            for t, ok in zip(times, successes, strict=True)
        ]
        network = fit_classifier(np.vstack(features), np.concatenate(labels), config.seed)
        calm = [f for f, ok in zip(features, successes, strict=True) if ok]
        familiar = _probability(network, np.vstack(calm)) if calm else np.array([0.5])
        beta = max(float(np.quantile(familiar, 1.0 - settings.thrifty_target_rate)), 1e-6)
        visited = np.concatenate([np.asarray(o.uncertainty_trace)[:, 1] for o in outcomes])
        delta = thrifty_quantile(visited, settings.thrifty_target_rate)
        path = learned_signal_artifact(context, self.loop)
        save_signal(path, network, risk_scale=beta, novelty_scale=delta)
        failed = sum(not ok for ok in successes)
        notes = {
            "risk_episodes": len(outcomes),
            "risk_failed_episodes": failed,
            "beta_H": beta,
            "delta": delta,
        }
        return Calibration(1.0, armed_from_start=True, study_notes=notes)


def learned_signal_artifact(context, loop: str) -> Path:
    """Where a learned signal's rule saves it: beside the study's CEM checkpoint, in the job's
    folder (``diagrams.algorithms.loops.learned_signal_path``)."""
    from diagrams.algorithms.loops import learned_signal_path

    if context.checkpoint is None:
        raise ValueError("the learned signals are saved beside the study's CEM checkpoint")
    return learned_signal_path(Path(context.checkpoint).parent, loop)


register(ThriftyRisk())
