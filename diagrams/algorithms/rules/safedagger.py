"""The discrepancy classifier of SafeDAgger (Zhang and Cho 2017) and LazyDAgger (Hoque et al.
2021): a classifier of the state predicts whether the learner's control strays from the
expert's by more than ``tau``, and the expert takes over while it says so (probability above
0.5). SafeDAgger hands back at the first tick it says otherwise; LazyDAgger adds hysteresis
(the study's hand-back: a lower level held for the dwell) to switch less often. The classifier
is fitted once per study on the job's own learner-alone rollouts of the mixture, labelled by
the expert (the ``relabel`` probe); ``tau`` is the ``discrepancy_quantile`` of the learner's
distance from the expert on the states of those rollouts that succeeded. Both armed from
t = 0."""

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

_FITTED: dict[int, dict] = {}
"""The classifier's notes per study context (both rules share one fit)."""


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


def fit_discrepancy(inputs: RuleInputs) -> dict:
    """Fits the classifier (once per study) and saves it for the discrepancy loops; returns
    its notes."""
    config, context = inputs.config, inputs.context
    if id(context) in _FITTED:
        return _FITTED[id(context)]
    window = tuple(context.cem.disturbance_time_range)
    trials = Trials(config.mixture(context.expert_knows), window, context.cem.duration)
    seeds = [(config.seed, DISCREPANCY_TAG, i) for i in range(config.rules.risk_episodes)]
    outcomes = learner_visits(context.pools("policy"), trials, seeds, ("relabel",))
    features, _, _, successes = visit_features(outcomes, context.cem.duration, "relabel")
    distances = discrepancies(outcomes)
    calm = [d for d, ok in zip(distances, successes, strict=True) if ok] or distances
    tau = float(np.quantile(np.concatenate(calm), config.rules.discrepancy_quantile))
    labels = (np.concatenate(distances) > tau).astype(float)
    network = fit_classifier(np.vstack(features), labels, config.seed)
    save_signal(learned_signal_artifact(context, "discrepancy"), network, risk_scale=0.5)
    _FITTED.clear()  # one study at a time
    _FITTED[id(context)] = {"discrepancy_tau": tau, "strays_share": float(labels.mean())}
    return _FITTED[id(context)]


@dataclasses.dataclass(frozen=True)
class SafeDagger:
    """The discrepancy classifier, handing back at once."""

    name: str = "safedagger"
    label: str = "discrepancy classifier (SafeDAgger)"
    order: int = 36
    loop: str = "discrepancy_immediate"
    safety_arm: bool = False

    def calibrate(self, inputs: RuleInputs) -> Calibration:
        """The shared classifier at its level 0.5 (the switch's threshold 1)."""
        return Calibration(1.0, armed_from_start=True, study_notes=fit_discrepancy(inputs))


@dataclasses.dataclass(frozen=True)
class LazyDagger:
    """The discrepancy classifier with hysteresis."""

    name: str = "lazy"
    label: str = "discrepancy, hysteresis (LazyDAgger)"
    order: int = 37
    loop: str = "discrepancy"
    safety_arm: bool = False

    def calibrate(self, inputs: RuleInputs) -> Calibration:
        """The shared classifier, with the study's hand-back."""
        return Calibration(1.0, armed_from_start=True, study_notes=fit_discrepancy(inputs))


register(SafeDagger())
register(LazyDagger())
