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
from diagrams.algorithms.rules import SWITCH_LOOP, Calibration, RuleInputs, arm_names, rules
from diagrams.algorithms.statistics import auroc, clopper_pearson_upper
from diagrams.algorithms.threshold import evaluate_thresholds, rollout_score
from diagrams.runtime.pool import LoopView, LoopWorker, RolloutPool
from diagrams.runtime.profile import stage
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


class LoopPools:
    """The study's rollout workers for every loop kind (``diagrams.algorithms.rules.LOOPS``)
    the job builds: one pool of ``LoopWorker`` processes, started the first time a study asks
    for a loop, each building a loop's rollout the first time a spec names it.

    Args:
        factories: Loop name -> a picklable factory of a worker's rollout in that loop (the
            loops the job supports).
        workers: Processes of the pool.
        pools: Loop name -> a pool already running (tests, or a job that shares one).
    """

    def __init__(
        self,
        factories: Mapping[str, Callable[[], object]] | None = None,
        workers: int = 1,
        pools: Mapping[str, RolloutPool] | None = None,
    ) -> None:
        self._factories = dict(factories or {})
        self._pools = dict(pools or {})
        self._shared: RolloutPool | None = None
        self.workers = workers

    @property
    def loops(self) -> frozenset[str]:
        """The loops this study can run."""
        return frozenset(self._factories) | frozenset(self._pools)

    def __call__(self, loop: str):
        """A pool running ``loop``'s specs (the shared one, started now if it is not)."""
        if loop in self._pools:
            return self._pools[loop]
        if loop not in self._factories:
            raise KeyError(f"this job runs no {loop!r} loop; it runs {sorted(self.loops)}")
        if self._shared is None:
            self._shared = RolloutPool(self._factories, self.workers, worker=LoopWorker)
        return LoopView(self._shared, loop)

    def close(self) -> None:
        """Stops the pool this object started."""
        if self._shared is not None:
            self._shared.close()
            self._shared = None

    def __enter__(self) -> "LoopPools":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclasses.dataclass(frozen=True)
class StudyContext:
    """What the deployable study shares with the job that runs it.

    Attributes:
        pools: The job's rollout workers, one pool per loop kind it supports.
        cem: The job's CEM settings (``T``, the ``t'`` window, the seed, the schedule).
        start: CEM's data-driven ``(mu0, sigma0)`` for the study's switch (in the unit of
            what it compares).
        heldout_signal: The policy's uncertainty on held-out demonstrations (ThriftyDAgger's
            data).
        paper_thresholds: Family label -> the paper's per-scenario learned threshold.
        expert_knows: The expert's model is told of the change.
        checkpoint: CEM's resumable history.
        progress: Show progress bars.
        novel_objects: Where the novel-object families draw their objects from (the camera
            job's ``novel_objects``; ``None`` where no family is one).
    """

    pools: LoopPools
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
        context.pools(config.switch_loop),
        mixture,
        cem.disturbance_time_range,
        cem.duration,
        make_objective(config.objective),
        armed_from_start=True,
    )
    return run_cem(
        score,
        cem,
        *context.start,
        checkpoint=context.checkpoint,
        progress=context.progress,
        label="mixture",
        stream=DEPLOYABLE_STREAM,
        upper=config.largest_threshold(),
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
            "switch": config.switch_description(),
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
            context.pools(config.switch_loop), trials, math.inf, seeds, desc=desc, probes=_PEAKS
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


def _arm_entry(summary: dict, oracle: float, loop: str) -> dict:
    """The ``DeployableArm`` of an ``evaluate_thresholds`` row, as JSON, beside the oracle's
    share on the same trials (``oracle``) and the loop its switch ran in."""
    arm = ArmSummary.from_json(summary)
    bound = clopper_pearson_upper(arm.failures, arm.trials)
    efficiency = arm.learner_share / oracle if oracle > 0 else None
    return DeployableArm.of(
        arm, failure_rate_upper_bound=bound, oracle_share=oracle, efficiency=efficiency, loop=loop
    ).to_json()


def oracle_shares(learner_alone: list) -> np.ndarray:
    """The hindsight oracle's learner share on the first ``n`` trials, for every ``n``:
    ``shares[n - 1]`` is the share of them the learner alone completes (a switch that knew
    each outcome would leave the learner in control there and hand over at ``t'`` elsewhere).
    ``learner_alone``: the learner-alone outcomes, in trial order."""
    successes = np.array([outcome.success for outcome in learner_alone], dtype=float)
    return np.cumsum(successes) / np.arange(1, successes.size + 1)


def _arm_loops(config: DeployableConfig, context: StudyContext) -> dict[str, str]:
    """Arm name -> the loop its switch runs in, for the arms this job can run."""
    loops = context.pools.loops
    resolved = {}
    for entry in rules():
        if entry.name not in arm_names(loops=loops):
            continue
        resolved[entry.name] = config.switch_loop if entry.loop == SWITCH_LOOP else entry.loop
    return resolved


def evaluate_families(
    config: DeployableConfig, context: StudyContext, calibrations: Mapping[str, Calibration]
) -> dict:
    """Every rule's arm on the same fresh trials of every family (common random numbers: the
    first ``config.trials``, and ``safety_trials`` for the safety arms), with the settings
    ``calibrations`` gives it (rule name -> ``Calibration``), each beside the hindsight oracle
    of the learner-alone arm on the same trials."""
    loops = _arm_loops(config, context)
    families = {}
    for family in config.families:
        window = family.disturbance_time_range or context.cem.disturbance_time_range
        evaluate = functools.partial(
            evaluate_thresholds,
            disturbance=family.family(context.expert_knows, context.novel_objects),
            disturbance_time_range=window,
            duration=context.cem.duration,
            seed=config.seed,  # the same trials in every pool: common random numbers
        )
        summaries, outcomes = {}, {}
        for loop in sorted(set(loops.values())):
            for names, trials in _by_trial_count(
                tuple(a for a in loops if loops[a] == loop), config
            ):
                rows, runs = evaluate(
                    context.pools(loop),
                    [calibrations[arm].for_family(family.label) for arm in names],
                    trials,
                    armed_from_start=[calibrations[arm].armed_from_start for arm in names],
                    desc=_label(context, f"arms {family.label}"),
                )
                summaries |= dict(zip(names, rows, strict=True))
                outcomes |= {
                    name: runs[i * trials : (i + 1) * trials] for i, name in enumerate(names)
                }
        oracle = oracle_shares(outcomes["learner_only"])
        arms = {
            arm: _arm_entry(summaries[arm], float(oracle[summaries[arm]["trials"] - 1]), loops[arm])
            for arm in arm_names()
            if arm in summaries
        }
        families[family.label] = _family_entry(family, window, calibrations, arms)
    return families


def _family_entry(family, window, calibrations: Mapping[str, Calibration], arms: dict) -> dict:
    """A family's metrics: its description, the rules' notes on it and its arms."""
    notes = {}
    for calibration in calibrations.values():
        notes |= calibration.family_notes.get(family.label, {})
    learner = arms["learner_only"]
    return {
        **family.description(),
        "learned_on": family.weight > 0,
        "disturbance_time_range_s": list(window),
        **notes,
        "oracle_share": learner["oracle_share"],
        "arms": arms,
    }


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


EFFICIENCY_DEMAND = 0.8
"""The efficiency an arm must reach on every family whose oracle share is at least
``ORACLE_DEMAND``."""

ORACLE_DEMAND = 0.5
"""Families where the learner alone succeeds at least this often are where it should drive."""

TAKEOVER_DEMAND = 1.5
"""The most take-overs per episode (ThriftyDAgger: 1.35 on peg insertion)."""


def criteria(families: dict, tolerance: float) -> dict:
    """Per arm, whether it meets each demand on every family: ``safe`` (success at least the
    expert's minus ``tolerance``), ``efficient`` (efficiency at least ``EFFICIENCY_DEMAND``
    where the oracle's share is at least ``ORACLE_DEMAND``), ``few_takeovers`` (at most
    ``TAKEOVER_DEMAND`` per episode), and ``all`` three."""
    names = [name for name in arm_names() if all(name in f["arms"] for f in families.values())]
    arms = {}
    for name in names:
        rows = [(f["arms"][name], f["arms"]["expert_only"]) for f in families.values()]
        safe = all(a["success_rate"] >= e["success_rate"] - tolerance - 1e-12 for a, e in rows)
        efficient = all(
            (a["efficiency"] or 0.0) >= EFFICIENCY_DEMAND - 1e-12
            for a, _ in rows
            if a["oracle_share"] >= ORACLE_DEMAND
        )
        few = all((a["takeovers_per_episode"] or 0.0) <= TAKEOVER_DEMAND for a, _ in rows)
        arms[name] = {
            "safe": safe,
            "efficient": efficient,
            "few_takeovers": few,
            "all": safe and efficient and few,
        }
    demands = {
        "tolerance": tolerance,
        "efficiency": EFFICIENCY_DEMAND,
        "oracle_share": ORACLE_DEMAND,
        "takeovers": TAKEOVER_DEMAND,
    }
    return {"demands": demands, "arms": arms}


def study_deployable(config: DeployableConfig, context: StudyContext) -> dict:
    """Learns, certifies and compares the deployable switch; returns its metrics."""
    with stage("cem"):
        cem = learn_over_mixture(config, context)
    learned = cem["learned_threshold"]
    trials = Trials(
        config.mixture(context.expert_knows, context.novel_objects),
        tuple(context.cem.disturbance_time_range),
        context.cem.duration,
    )
    with stage("certification"):
        certification = certify(
            context.pools(config.switch_loop),
            trials,
            learned,
            config.certification,
            config.objective.tolerance,
            context.progress,
            armed=True,
            upper=config.largest_threshold(),
        )
    inputs = RuleInputs(config, context, learned, certification)
    runnable = arm_names(loops=context.pools.loops)
    calibrations = {}
    for rule in rules():
        if rule.name in runnable:
            with stage("rules"), stage(rule.name):
                calibrations[rule.name] = rule.calibrate(inputs)
    thresholds = {name: c.threshold for name, c in calibrations.items() if c.threshold is not None}
    with stage("families"):
        families = evaluate_families(config, context, calibrations)
    with stage("detection"):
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
        "switch_loop": config.switch_loop,
        "expert_model": type(config.expert_model).__name__,
        "families": families,
        "family_order": [family.label for family in config.families],  # JSON sorts keys
        "detection": detected,
        "safety": _safety(families, config.objective.tolerance),
        "criteria": criteria(families, config.objective.tolerance),
        "rules": {name: dict(c.study_notes) for name, c in calibrations.items() if c.study_notes},
        "switch": config.switch_description(),
    }


def signal_box(task: Task, period: float, config: DeployableConfig, wanted: bool):
    """The study's signal box for a worker's loop: the expert model's surprise combined with
    the policy's uncertainty (``None`` when not ``wanted`` or the config has no signal)."""
    if not wanted or config.signal is None:
        return None
    return ModelSurpriseSignal(task.expert_model(), period, config.signal)


def run_deployable_stage(
    config: DeployableConfig,
    factories: Mapping[str, Callable[[], object]],
    workers: int,
    output: Path,
    **context,
) -> dict:
    """A job's deployable stage: every rule's arm in its loop's pool (``factories``: loop
    name -> a picklable factory of a worker's rollout in it; a rule whose loop the job lacks
    is left out); returns the metrics (``diagrams.reports.deployable_report`` draws them).

    Args:
        config: The study's settings.
        factories: The loops the job supports (``config.switch_loop`` among them).
        workers: Processes per pool.
        output: The job's output folder (CEM's history and the figure go there).
        **context: The other ``StudyContext`` fields (``cem``, ``start``, ``heldout_signal``,
            ``paper_thresholds``, ``expert_knows``, ``progress``, ``novel_objects``).
    """
    if config.switch_loop not in factories:
        raise ValueError(
            f"DeployableConfig.switch_loop {config.switch_loop!r} is not a loop this job runs "
            f"({sorted(factories)})"
        )
    with LoopPools(factories, workers) as pools:
        study = StudyContext(pools=pools, checkpoint=output / "cem_deployable.json", **context)
        return study_deployable(config, study)
