"""SafeDAgger's rule (Zhang and Cho 2017): a classifier of the state predicts whether the
learner's control strays from the expert's by more than ``tau``; the expert takes over when
it says so (probability above 0.5) and hands back, as the study's switch does, once it has
said otherwise for the dwell. The classifier is fitted on the job's own learner-alone rollouts
of the mixture, labelled by the expert (the ``relabel`` probe); ``tau`` is the
``discrepancy_quantile`` of the learner's distance from the expert on the states of those
rollouts that succeeded. Armed from t = 0."""

import dataclasses

import numpy as np

from diagrams.algorithms.certification import Trials
from diagrams.algorithms.learned_risk import (
    fit_classifier,
    learner_visits,
    save_signal,
    visit_features,
)
from diagrams.algorithms.rules.registry import Calibration, RuleInputs, register
from diagrams.algorithms.rules.thrifty_risk import learned_signal_artifact

DISCREPANCY_TAG = 611957
"""Seed word of the rollouts the classifier is fitted on."""


def discrepancies(outcomes: list) -> list[np.ndarray]:
    """Per outcome, the distance of the applied (learner's) control from the expert's label at
    each visited state."""
    result = []
    for outcome in outcomes:
        visit = outcome.probes["relabel"]
        controls = np.asarray(visit["controls"], dtype=float).reshape(len(visit["states"]), -1)
        labels = np.asarray(visit["labels"], dtype=float).reshape(controls.shape)
        result.append(np.linalg.norm(controls - labels, axis=1))
    return result


@dataclasses.dataclass(frozen=True)
class SafeDaggerClassifier:
    """The discrepancy classifier, with hand-back."""

    name: str = "safedagger"
    label: str = "discrepancy classifier (SafeDAgger)"
    order: int = 37
    loop: str = "discrepancy"
    safety_arm: bool = False

    def calibrate(self, inputs: RuleInputs) -> Calibration:
        """Fits the classifier and saves it for the ``discrepancy`` loop."""
        config, context = inputs.config, inputs.context
        window = tuple(context.cem.disturbance_time_range)
        trials = Trials(config.mixture(context.expert_knows), window, context.cem.duration)
        seeds = [(config.seed, DISCREPANCY_TAG, i) for i in range(config.rules.risk_episodes)]
        outcomes = learner_visits(context.pools("policy"), trials, seeds, probe="relabel")
        features, _, _, successes = visit_features(outcomes, context.cem.duration, "relabel")
        distances = discrepancies(outcomes)
        calm = [d for d, ok in zip(distances, successes, strict=True) if ok] or distances
        tau = float(np.quantile(np.concatenate(calm), config.rules.discrepancy_quantile))
        labels = (np.concatenate(distances) > tau).astype(float)
        network = fit_classifier(np.vstack(features), labels, config.seed)
        save_signal(learned_signal_artifact(context, self.loop), network, risk_scale=0.5)
        notes = {"discrepancy_tau": tau, "strays_share": float(labels.mean())}
        return Calibration(1.0, armed_from_start=True, study_notes=notes)


register(SafeDaggerClassifier())
