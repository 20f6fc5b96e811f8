"""One switch a user can deploy: a threshold learned over a mixture of disturbances, certified on
fresh rollouts, and compared with the peers' switching rules on the same trials.

The paper learns one threshold per scenario, for a disturbance known in advance. A deployed
switch meets whatever comes, so here:

1. CEM learns one threshold over a ``DisturbanceMixture`` of the config's families with a
   positive weight (the paper's three cart masses among them), under a selectable objective
   (``diagrams.algorithms.objectives``; ``constrained`` by default: the learner's share subject to
   a failure rate within ``tolerance``);
2. ``diagrams.algorithms.certification`` calibrates it on fresh mixture rollouts: a Clopper-Pearson
   bound on its failure rate, a Learn-then-Test choice, and a second fresh set that must stay
   within the chosen threshold's bound;
3. every family of the config (those learned on and those held out: other magnitudes, other
   plant parameters, other times) runs the same fresh trials under each arm: the expert alone,
   the learner alone, a fixed hand-picked threshold (DropoutDAgger), the ThriftyDAgger
   quantile, a split-conformal threshold, the paper's per-scenario CEM threshold, this
   mixture's CEM threshold and its certified choice: the registered rules
   (``diagrams.algorithms.rules``, one module each).

``study_deployable`` returns the metrics and ``run_deployable_stage`` is a job's whole stage
(its two pools); the settings are in ``diagrams.algorithms.deployable_config``, the
tables and the figure in ``diagrams.reports.deployable_report``. A family is a plant-parameter
change or a novel object (the camera job's).
"""

import contextlib
import dataclasses
import functools
import math
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from diagrams.algorithms.cem import CemConfig, run_cem
from diagrams.algorithms.certification import (
    Trials,
    certify,
    run_trials,
)
from diagrams.algorithms.deployable_config import DeployableConfig
from diagrams.algorithms.objectives import make_objective
from diagrams.algorithms.records import ArmSummary, CemSummary, DeployableArm, SafetyVerdict
from diagrams.algorithms.rules import Calibration, RuleInputs, arm_names, rules
from diagrams.algorithms.statistics import auroc, clopper_pearson_upper
from diagrams.algorithms.threshold import evaluate_thresholds, rollout_score
from diagrams.runtime.pool import RolloutPool
from diagrams.tasks.base import Task
from systems.model_surprise import ModelSurpriseSignal
from systems.perception.novel_object import NovelObjectConfig

DETECTION_TAG = 175447
"""Seed word of the detection trials."""

_PEAKS = ("signal_peaks",)
"""The probes the detection study asks for."""

DETECTION_FLOOR = 1e-6
"""Scaled signal values below this count as 0 in the detection AUROCs (numerical noise; the
policy's scaled uncertainties are far above it)."""

DEPLOYABLE_STREAM = 999_983
"""CEM's random stream for the mixture (the per-scenario streams are the masses in grams)."""


@dataclasses.dataclass(frozen=True)
class StudyContext:
    """What the deployable study shares with the job that runs it.

    Attributes:
        pool: Rollout workers whose switch compares the policy's uncertainty (the peers'
            signal; their rules, the experts' and learners' arms and split conformal's
            calibration run here).
        signal_pool: Rollout workers whose loops carry the deployable signal box (the mixture's
            CEM, its certification, its arms and the detection study run here); ``pool`` when
            the study has no signal box.
        cem: The job's CEM settings (``T``, the ``t'`` window, the seed, the schedule).
        start: CEM's data-driven ``(mu0, sigma0)``.
        heldout_signal: The switching signal on held-out demonstrations (ThriftyDAgger's data).
        paper_thresholds: Family label -> the paper's per-scenario learned threshold.
        expert_knows: The expert's model is told of the change.
        checkpoint: CEM's resumable history.
        progress: Show progress bars.
        novel_objects: Where the novel-object families draw their objects from (the camera
            job's ``novel_objects``; ``None`` where no family is one).
    """

    pool: RolloutPool
    signal_pool: RolloutPool
    cem: CemConfig
    start: tuple[float, float]
    heldout_signal: np.ndarray
    paper_thresholds: Mapping[str, float]
    expert_knows: bool
    checkpoint: Path | None
    progress: bool
    novel_objects: NovelObjectConfig | None = None


def _label(context: StudyContext, name: str) -> str | None:
    """A progress bar's label when the study shows progress."""
    return name if context.progress else None


def learn_over_mixture(config: DeployableConfig, context: StudyContext) -> dict:
    """CEM over the mixture under ``config.objective``; the history as ``run_cem`` returns it."""
    cem = dataclasses.replace(context.cem, environments_per_episode=config.environments_per_episode)
    mixture = config.mixture(context.expert_knows, context.novel_objects)
    score = rollout_score(
        context.signal_pool,
        mixture,
        cem.disturbance_time_range,
        cem.duration,
        make_objective(config.objective),
    )
    return run_cem(
        score,
        cem,
        *context.start,
        checkpoint=context.checkpoint,
        progress=context.progress,
        label="mixture",
        stream=DEPLOYABLE_STREAM,
        depends_on={
            "mixture": [dataclasses.asdict(f) for f in config.families if f.weight > 0],
            "objective": dataclasses.asdict(config.objective),
            "expert_knows": context.expert_knows,
            "expert_model": [
                type(config.expert_model).__name__,
                dataclasses.asdict(config.expert_model),
            ],
            "novel_objects": None
            if context.novel_objects is None
            else dataclasses.asdict(context.novel_objects),
        },
    )


def detection(config: DeployableConfig, context: StudyContext) -> dict:
    """Per family and signal: the AUROC of the signal's peak in the window after ``t'``
    against its peak before ``t'`` on learner-only trials (1: the signal always rises when the
    disturbance comes; 0.5: blind to it), and the median peaks."""
    result = {}
    for family in config.families:
        window = family.disturbance_time_range or context.cem.disturbance_time_range
        trials = Trials(
            family.family(context.expert_knows, context.novel_objects),
            tuple(window),
            context.cem.duration,
        )
        seeds = [(config.seed, DETECTION_TAG, trial) for trial in range(config.detection_trials)]
        desc = _label(context, f"detection {family.label}")
        outcomes = run_trials(
            context.signal_pool, trials, math.inf, seeds, desc=desc, probes=_PEAKS
        )
        peaks = [outcome.probes["signal_peaks"] for outcome in outcomes]
        result[family.label] = {
            name: _detection_entry(np.array([p[name] for p in peaks])) for name in peaks[0]
        }
    return result


def _detection_entry(peaks: np.ndarray) -> dict:
    """``peaks``: ``(trials, 2)`` of ``[before, after]`` (``inf``: a non-finite signal,
    ``-inf``: an empty window). Peaks below ``DETECTION_FLOOR`` are ties at 0 in the AUROC:
    an exact model's surprise is rounding (about 1e-11 scaled), and a larger rounding after
    ``t'`` is no detection."""
    floored = np.where(np.abs(peaks) < DETECTION_FLOOR, 0.0, peaks)
    return {
        "auroc": auroc(floored[:, 0], floored[:, 1]),
        "median_peak_before": float(np.median(peaks[:, 0])),
        "median_peak_after": float(np.median(peaks[:, 1])),
    }


def _arm_entry(summary: dict) -> dict:
    """The ``DeployableArm`` of an ``evaluate_thresholds`` row, as JSON."""
    arm = ArmSummary.from_json(summary)
    bound = clopper_pearson_upper(arm.failures, arm.trials)
    return DeployableArm.of(arm, bound).to_json()


def evaluate_families(
    config: DeployableConfig, context: StudyContext, calibrations: Mapping[str, Calibration]
) -> dict:
    """Every rule's arm on the same ``config.trials`` fresh trials of every family, with the
    settings ``calibrations`` gives it (rule name -> ``Calibration``; those armed from the start
    run from t = 0: the expert alone, and the certified switch when nothing was certified)."""
    families = {}
    for family in config.families:
        window = family.disturbance_time_range or context.cem.disturbance_time_range
        evaluate = functools.partial(
            evaluate_thresholds,
            disturbance=family.family(context.expert_knows, context.novel_objects),
            disturbance_time_range=window,
            duration=context.cem.duration,
            seed=config.seed,  # the same trials in both pools: common random numbers
        )
        arms = {}
        groups = (
            (context.pool, arm_names(uses_signal=False)),
            (context.signal_pool, arm_names(uses_signal=True)),
        )
        for pool, group in groups:
            for names, trials in _by_trial_count(group, config):
                summaries, _ = evaluate(
                    pool,
                    [calibrations[arm].for_family(family.label) for arm in names],
                    trials,
                    armed_from_start=[calibrations[arm].armed_from_start for arm in names],
                    desc=_label(context, f"arms {family.label}"),
                )
                arms |= {arm: _arm_entry(s) for arm, s in zip(names, summaries, strict=True)}
        notes = {}
        for calibration in calibrations.values():
            notes |= calibration.family_notes.get(family.label, {})
        families[family.label] = {
            **family.description(),
            "learned_on": family.weight > 0,
            "disturbance_time_range_s": list(window),
            **notes,
            "arms": {arm: arms[arm] for arm in arm_names()},
        }
    return families


def _by_trial_count(names: tuple[str, ...], config: DeployableConfig) -> list[tuple]:
    """``names`` grouped by their trial count: ``[(arms, trials), ...]`` (the safety arms run
    ``safety_trials`` when it is set, the others ``trials``; one group when they agree)."""
    safety = config.trials if config.safety_trials is None else config.safety_trials
    if safety == config.trials:
        return [(names, config.trials)]
    safety_arms = arm_names(safety_arm=True)
    others = tuple(arm for arm in names if arm not in safety_arms)
    verdict = tuple(arm for arm in names if arm in safety_arms)
    return [(arms, n) for arms, n in ((others, config.trials), (verdict, safety)) if arms]


def _safety(families: dict, tolerance: float) -> dict:
    """Per family: the deployable switch's success minus the expert's; and the verdict."""
    gaps = {
        label: f["arms"]["deployable"]["success_rate"] - f["arms"]["expert_only"]["success_rate"]
        for label, f in families.items()
    }
    return SafetyVerdict(
        tolerance=tolerance,
        success_minus_expert=gaps,
        worst_gap=min(gaps.values()),
        within_tolerance_on_every_family=all(g >= -tolerance - 1e-12 for g in gaps.values()),
    ).to_json()


def study_deployable(config: DeployableConfig, context: StudyContext) -> dict:
    """Learns, certifies and compares the deployable switch; returns its metrics."""
    cem = learn_over_mixture(config, context)
    learned = cem["learned_threshold"]
    trials = Trials(
        config.mixture(context.expert_knows, context.novel_objects),
        tuple(context.cem.disturbance_time_range),
        context.cem.duration,
    )
    certification = certify(
        context.signal_pool,
        trials,
        learned,
        config.certification,
        config.objective.tolerance,
        context.progress,
    )
    inputs = RuleInputs(config, context, learned, certification)
    calibrations = {rule.name: rule.calibrate(inputs) for rule in rules()}
    thresholds = {name: c.threshold for name, c in calibrations.items() if c.threshold is not None}
    families = evaluate_families(config, context, calibrations)
    detected = detection(config, context)
    return {
        "mixture": [
            {"label": f.label, "weight": f.weight, **f.description()}
            for f in config.families
            if f.weight > 0
        ],
        "objective": dataclasses.asdict(config.objective),
        "learned_threshold": learned,
        "cem": CemSummary.from_json(cem).to_json(),
        "certification": certification,
        "thresholds": thresholds,
        "signal": None if config.signal is None else dataclasses.asdict(config.signal),
        "expert_model": type(config.expert_model).__name__,
        "families": families,
        "family_order": [family.label for family in config.families],  # JSON sorts keys
        "detection": detected,
        "safety": _safety(families, config.objective.tolerance),
    }


def signal_box(task: Task, period: float, config: DeployableConfig, wanted: bool):
    """The study's signal box for a worker's loop: the expert model's surprise combined with
    the policy's uncertainty (``None`` when not ``wanted`` or the config has no signal)."""
    if not wanted or config.signal is None:
        return None
    return ModelSurpriseSignal(task.expert_model(), period, config.signal)


def run_deployable_stage(
    config: DeployableConfig,
    pool: RolloutPool,
    signal_factory: Callable[[], object],
    workers: int,
    output: Path,
    **context,
) -> dict:
    """A job's deployable stage: the peers' arms on ``pool``, the switch's own on a second pool
    of ``signal_factory``'s loops (which carry its signal box; ``pool`` itself when
    ``config.signal`` is ``None``); returns the metrics (``diagrams.reports.deployable_report``
    draws them).

    Args:
        config: The study's settings.
        pool: Rollout workers whose switch compares the policy's uncertainty.
        signal_factory: Builds a worker's rollout with the signal box (picklable).
        workers: Processes of the second pool.
        output: The job's output folder (CEM's history and the figure go there).
        **context: The other ``StudyContext`` fields (``cem``, ``start``, ``heldout_signal``,
            ``paper_thresholds``, ``expert_knows``, ``progress``, ``novel_objects``).
    """
    if config.signal is None:
        signal_pool = contextlib.nullcontext(pool)
    else:
        signal_pool = RolloutPool(signal_factory, workers)
    with signal_pool as signals:
        study = StudyContext(
            pool=pool, signal_pool=signals, checkpoint=output / "cem_deployable.json", **context
        )
        return study_deployable(config, study)
