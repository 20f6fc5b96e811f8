"""One switch a user can deploy: a threshold learned over a mixture of disturbances, certified on
fresh rollouts, and compared with the peers' switching rules on the same trials.

The paper learns one threshold per scenario, for a disturbance known in advance. A deployed
switch meets whatever comes, so here:

1. CEM learns one threshold over a ``DisturbanceMixture`` of the config's families with a
   positive weight (the paper's three cart masses among them), under a selectable objective
   (``diagrams.study.objectives``; ``constrained`` by default: the learner's share subject to
   a failure rate within ``tolerance``);
2. ``diagrams.study.certification`` calibrates it on fresh mixture rollouts: a Clopper-Pearson
   bound on its failure rate, a Learn-then-Test choice, and a second fresh set that must stay
   within the chosen threshold's bound;
3. every family of the config (those learned on and those held out: other magnitudes, other
   plant parameters, other times) runs the same fresh trials under each arm: the expert alone,
   the learner alone, a fixed hand-picked threshold (DropoutDAgger), the ThriftyDAgger
   quantile, a split-conformal threshold, the paper's per-scenario CEM threshold, this
   mixture's CEM threshold and its certified choice (``diagrams.study.switching_rules``).

``study_deployable`` returns the metrics; ``deployable_report`` and ``plot_deployable`` render
them.
"""

import dataclasses
import functools
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from diagrams.disturbances import DisturbanceMixture, ParameterChangeFamily
from diagrams.study.cem import CemConfig, run_cem
from diagrams.study.certification import (
    CertificationConfig,
    Trials,
    certify,
    ladder_rows,
    run_trials,
)
from diagrams.study.markdown import fmt, table
from diagrams.study.objectives import ObjectiveConfig, make_objective
from diagrams.study.outputs import save_figure
from diagrams.study.pool import RolloutPool
from diagrams.study.statistics import auroc, clopper_pearson_upper
from diagrams.study.switching_rules import episode_scores, split_conformal, thrifty_quantile
from diagrams.study.threshold import evaluate_thresholds, rollout_score
from systems.model_surprise import ModelSurpriseConfig
from systems.validation import check_count, check_non_negative, check_probability, check_window

CONFORMAL_TAG = 155921
"""Seed word of the split-conformal calibration episodes."""

DETECTION_TAG = 175447
"""Seed word of the detection trials."""

_TRACE, _PEAKS = ("uncertainty_trace",), ("signal_peaks",)
"""The probes split conformal and the detection study ask for."""

DEPLOYABLE_STREAM = 999_983
"""CEM's random stream for the mixture (the per-scenario streams are the masses in grams)."""


@dataclasses.dataclass
class FamilyConfig:
    """One disturbance family: plant parameters that take new values at ``t'``.

    Attributes:
        label: Its name in tables (e.g. ``cart_mass=0.1``).
        values: Parameter name -> value from ``t'`` on (empty: nothing changes).
        weight: Its weight in the mixture the threshold is learned on (0: held out, evaluated
            only).
        disturbance_time_range: ``t'`` window of its evaluation (``None``: the study's).
    """

    label: str = ""
    values: dict[str, float] = dataclasses.field(default_factory=dict)
    weight: float = 0.0
    disturbance_time_range: list[float] | None = None

    def validate(self, owner: str, parameter_names: Sequence[str]) -> None:
        """Raises ValueError naming the bad field (``owner`` is the path it sits at)."""
        unknown = set(self.values) - set(parameter_names)
        if unknown:
            raise ValueError(
                f"{owner}.values names {sorted(unknown)}, not parameters {list(parameter_names)}"
            )
        check_non_negative(owner, weight=self.weight)
        if self.disturbance_time_range is not None:
            check_window(owner, "disturbance_time_range", self.disturbance_time_range)

    def family(self, expert_knows: bool) -> ParameterChangeFamily | None:
        """The picklable family a ``RolloutSpec`` carries (``None`` when nothing changes)."""
        if not self.values:
            return None
        return ParameterChangeFamily(tuple(sorted(self.values.items())), expert_knows)


def _default_families() -> list[FamilyConfig]:
    paper = [
        FamilyConfig(f"cart_mass={mass:g}", {"cart_mass": mass}, weight=1.0)
        for mass in (0.1, 0.2, 0.3)
    ]
    held_out = [
        FamilyConfig("cart_mass=0.05", {"cart_mass": 0.05}),  # another magnitude
        FamilyConfig("pole_mass=0.3", {"pole_mass": 0.3}),  # another parameter: 3x the pole
        FamilyConfig("gravity=12.25", {"gravity": 12.25}),  # another parameter: +25%
        FamilyConfig(  # another time: the paper's hardest mass while balancing
            "cart_mass=0.1 late", {"cart_mass": 0.1}, disturbance_time_range=[1.5, 3.0]
        ),
    ]
    return paper + held_out


@dataclasses.dataclass
class SwitchingRulesConfig:
    """The peers' rules.

    Attributes:
        fixed_threshold: DropoutDAgger's hand-picked threshold.
        thrifty_target_rate: ThriftyDAgger's target rate of help requests on held-out states.
        conformal_alpha: Split conformal's allowed rate of hand-overs on nominal episodes.
        conformal_episodes: Nominal learner-only episodes that calibrate it.
    """

    fixed_threshold: float = 3.0  # the middle of the paper-study grid
    thrifty_target_rate: float = 0.01  # ThriftyDAgger's default-scale target
    conformal_alpha: float = 0.1
    conformal_episodes: int = 50  # ceil(51 * 0.9) = 46th of 50 scores

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        owner = "SwitchingRulesConfig"
        check_non_negative(owner, fixed_threshold=self.fixed_threshold)
        check_probability(
            owner,
            thrifty_target_rate=self.thrifty_target_rate,
            conformal_alpha=self.conformal_alpha,
        )
        check_count(owner, conformal_episodes=self.conformal_episodes)


@dataclasses.dataclass
class DeployableConfig:
    """The deployable switch's study.

    Attributes:
        enabled: Run it (after the paper's per-scenario study).
        families: The disturbance families; those with a positive weight form the mixture.
        objective: What CEM maximises (``constrained`` keeps failures within its tolerance).
        environments_per_episode: CEM's shared environments per episode (more than the
            per-scenario study's: they are drawn from the mixture).
        certification: The calibration of the learned threshold.
        rules: The peers' rules.
        signal: The switching signal: the policy's uncertainty combined with the expert
            model's one-step surprise (``systems.model_surprise``), or ``null`` for the policy's
            uncertainty alone (the paper's).
        detection_trials: Learner-only trials per family that measure how well each signal
            detects it (AUROC of its peak after ``t'`` against its peak before).
        trials: Fresh trials per family and arm.
        seed: Seed of those trials.
    """

    enabled: bool = True
    families: list[FamilyConfig] = dataclasses.field(default_factory=_default_families)
    objective: ObjectiveConfig = dataclasses.field(
        default_factory=lambda: ObjectiveConfig(name="constrained")
    )
    environments_per_episode: int = 8  # about two per family of the mixture
    certification: CertificationConfig = dataclasses.field(default_factory=CertificationConfig)
    rules: SwitchingRulesConfig = dataclasses.field(default_factory=SwitchingRulesConfig)
    signal: ModelSurpriseConfig | None = dataclasses.field(default_factory=ModelSurpriseConfig)
    detection_trials: int = 50
    trials: int = 100
    seed: int = 8675309

    def validate(self, parameter_names: Sequence[str]) -> None:
        """Raises ValueError naming the bad field."""
        if not self.families:
            raise ValueError("DeployableConfig.families must name at least one family")
        labels = [family.label for family in self.families]
        if len(set(labels)) != len(labels) or "" in labels:
            raise ValueError(f"DeployableConfig.families labels must be unique, got {labels}")
        for index, family in enumerate(self.families):
            family.validate(f"DeployableConfig.families[{index}]", parameter_names)
        if not any(family.weight > 0 for family in self.families):
            raise ValueError("DeployableConfig.families: at least one weight must be > 0")
        check_count(
            "DeployableConfig",
            environments_per_episode=self.environments_per_episode,
            trials=self.trials,
            detection_trials=self.detection_trials,
        )
        if self.signal is not None:
            self.signal.validate()
        self.objective.validate()
        self.certification.validate()
        self.rules.validate()

    def mixture(self, expert_knows: bool) -> DisturbanceMixture:
        """The families with a positive weight, drawn by weight."""
        return DisturbanceMixture(
            tuple((f.weight, f.family(expert_knows)) for f in self.families if f.weight > 0)
        )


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


def _label(context: StudyContext, name: str) -> str | None:
    """A progress bar's label when the study shows progress."""
    return name if context.progress else None


def learn_over_mixture(config: DeployableConfig, context: StudyContext) -> dict:
    """CEM over the mixture under ``config.objective``; the history as ``run_cem`` returns it."""
    cem = dataclasses.replace(context.cem, environments_per_episode=config.environments_per_episode)
    mixture = config.mixture(context.expert_knows)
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
        },
    )


def conformal_threshold(config: DeployableConfig, context: StudyContext) -> float:
    """Split conformal over nominal learner-only episodes' largest signal after ``t'``."""
    rules = config.rules
    nominal = Trials(None, tuple(context.cem.disturbance_time_range), context.cem.duration)
    episodes = [
        (config.seed, CONFORMAL_TAG, episode) for episode in range(rules.conformal_episodes)
    ]
    desc = _label(context, "split conformal")
    outcomes = run_trials(context.pool, nominal, math.inf, episodes, desc=desc, probes=_TRACE)
    scores = episode_scores(
        [o.uncertainty_trace for o in outcomes], [o.disturbance_time for o in outcomes]
    )
    return split_conformal(scores, rules.conformal_alpha)


def detection(config: DeployableConfig, context: StudyContext) -> dict:
    """Per family and signal: the AUROC of the signal's peak in the window after ``t'``
    against its peak before ``t'`` on learner-only trials (1: the signal always rises when the
    disturbance comes; 0.5: blind to it), and the median peaks."""
    result = {}
    for family in config.families:
        window = family.disturbance_time_range or context.cem.disturbance_time_range
        trials = Trials(family.family(context.expert_knows), tuple(window), context.cem.duration)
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
    ``-inf``: an empty window)."""
    return {
        "auroc": auroc(peaks[:, 0], peaks[:, 1]),
        "median_peak_before": float(np.median(peaks[:, 0])),
        "median_peak_after": float(np.median(peaks[:, 1])),
    }


def _paper_threshold(label: str, paper: Mapping[str, float]) -> tuple[float, bool]:
    """The paper's threshold for ``label``: its own scenario's, else (no scenario was learned
    for this disturbance) the median of all of them. ``(threshold, had_its_own)``."""
    if label in paper:
        return float(paper[label]), True
    return float(np.median(list(paper.values()))), False


ARMS = (
    "expert_only",
    "learner_only",
    "fixed",
    "thrifty",
    "conformal",
    "paper_cem",
    "mixture_cem",
    "deployable",
)
"""The arms of the per-family comparison, in table order (``deployable``: ours, certified)."""

SIGNAL_ARMS = ("mixture_cem", "deployable")
"""The arms whose switch compares the deployable signal (``StudyContext.signal_pool``); the
others compare the policy's uncertainty, as their rules were made for."""

PEER_ARMS = tuple(arm for arm in ARMS if arm not in SIGNAL_ARMS)
"""The arms on ``StudyContext.pool``."""


def _arm_entry(summary: dict) -> dict:
    keys = (
        "threshold",
        "trials",
        "failures",
        "success_rate",
        "learner_share",
        "context_switches",
        "mean_expert_solves",
        "median_handover_delay_s",
    )
    entry = {key: summary[key] for key in keys}
    bound = clopper_pearson_upper(summary["failures"], summary["trials"])
    entry["failure_rate_upper_bound"] = bound
    return entry


def evaluate_families(
    config: DeployableConfig, context: StudyContext, thresholds: dict, expert_arms: set
) -> dict:
    """Every arm on the same ``config.trials`` fresh trials of every family; the arms named in
    ``expert_arms`` are armed from t = 0 (the expert alone, and the certified switch when
    nothing was certified)."""
    families = {}
    for family in config.families:
        paper, own = _paper_threshold(family.label, context.paper_thresholds)
        named = thresholds | {"paper_cem": paper}
        window = family.disturbance_time_range or context.cem.disturbance_time_range
        evaluate = functools.partial(
            evaluate_thresholds,
            trials=config.trials,
            disturbance=family.family(context.expert_knows),
            disturbance_time_range=window,
            duration=context.cem.duration,
            seed=config.seed,  # the same trials in both pools: common random numbers
        )
        arms = {}
        for pool, names in ((context.pool, PEER_ARMS), (context.signal_pool, SIGNAL_ARMS)):
            summaries, _ = evaluate(
                pool,
                [named[arm] for arm in names],
                armed_from_start=[arm in expert_arms for arm in names],
                desc=_label(context, f"arms {family.label}"),
            )
            arms |= {arm: _arm_entry(s) for arm, s in zip(names, summaries, strict=True)}
        families[family.label] = {
            "values": dict(family.values),
            "learned_on": family.weight > 0,
            "disturbance_time_range_s": list(window),
            "paper_threshold_is_its_own": own,
            "arms": {arm: arms[arm] for arm in ARMS},
        }
    return families


def _safety(families: dict, tolerance: float) -> dict:
    """Per family: the deployable switch's success minus the expert's; and the verdict."""
    gaps = {
        label: f["arms"]["deployable"]["success_rate"] - f["arms"]["expert_only"]["success_rate"]
        for label, f in families.items()
    }
    return {
        "tolerance": tolerance,
        "success_minus_expert": gaps,
        "worst_gap": min(gaps.values()),
        "within_tolerance_on_every_family": all(g >= -tolerance - 1e-12 for g in gaps.values()),
    }


def study_deployable(config: DeployableConfig, context: StudyContext) -> dict:
    """Learns, certifies and compares the deployable switch; returns its metrics."""
    cem = learn_over_mixture(config, context)
    learned = cem["learned_threshold"]
    trials = Trials(
        config.mixture(context.expert_knows),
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
    thresholds = {
        "expert_only": 0.0,
        "learner_only": math.inf,
        "fixed": config.rules.fixed_threshold,
        "thrifty": thrifty_quantile(context.heldout_signal, config.rules.thrifty_target_rate),
        "conformal": conformal_threshold(config, context),
        "mixture_cem": learned,
        "deployable": certification["chosen_threshold"],
    }
    expert_arms = {"expert_only"} | ({"deployable"} if certification["falls_back"] else set())
    families = evaluate_families(config, context, thresholds, expert_arms)
    detected = detection(config, context)
    summary_keys = ("mu0", "sigma0", "mu", "sigma", "converged_episode", "sigma_shrink")
    return {
        "mixture": [
            {"label": f.label, "weight": f.weight, "values": dict(f.values)}
            for f in config.families
            if f.weight > 0
        ],
        "objective": dataclasses.asdict(config.objective),
        "learned_threshold": learned,
        "cem": {key: cem[key] for key in summary_keys} | {"episodes": cem["episodes"]},
        "certification": certification,
        "thresholds": thresholds,
        "signal": None if config.signal is None else dataclasses.asdict(config.signal),
        "families": families,
        "family_order": [family.label for family in config.families],  # JSON sorts keys
        "detection": detected,
        "safety": _safety(families, config.objective.tolerance),
    }


ARM_LABELS = {
    "expert_only": "expert only",
    "learner_only": "learner only",
    "fixed": "fixed (DropoutDAgger)",
    "thrifty": "quantile (ThriftyDAgger)",
    "conformal": "split conformal",
    "paper_cem": "per-scenario CEM (paper)",
    "mixture_cem": "mixture CEM",
    "deployable": "mixture CEM, certified (ours)",
}
"""Table names of the arms."""


def family_rows(family: dict) -> list[list[str]]:
    """Report rows of one family: ``[arm, threshold, success, share, switches, expert solves,
    failure bound]``."""
    rows = []
    for arm in ARMS:
        entry = family["arms"][arm]
        rows.append(
            [
                ARM_LABELS[arm],
                fmt(entry["threshold"], ".4g"),
                fmt(entry["success_rate"], ".3f"),
                fmt(entry["learner_share"], ".3f"),
                fmt(entry["context_switches"], ".2f"),
                fmt(entry["mean_expert_solves"], ".0f"),
                fmt(entry["failure_rate_upper_bound"], ".3f"),
            ]
        )
    return rows


FAMILY_HEADER = (
    "arm",
    "threshold",
    "success",
    "learner share",
    "switches / episode",
    "expert solves / episode",
    "failure bound (95%)",
)


def deployable_report(metrics: dict, level: int = 2) -> list[str]:
    """The report's section on the deployable switch, its heading at markdown ``level``."""
    certification, safety = metrics["certification"], metrics["safety"]
    confirmation = certification["confirmation"]
    objective = metrics["objective"]
    lines = [
        "#" * level + " One deployable switch",
        "",
        f"CEM learned {fmt(metrics['learned_threshold'], '.4g')} over the mixture"
        f" {', '.join(m['label'] for m in metrics['mixture'])} with the `{objective['name']}`"
        f" objective (tolerance {objective['tolerance']:g}). Certification on"
        f" {certification['calibration_trials']} fresh mixture trials: the expert failed"
        f" {certification['expert_failures']}, risk {certification['risk']:.3f},"
        f" delta {certification['delta']:g}; chosen threshold"
        f" {fmt(certification['chosen_threshold'], '.4g')}, certified failure-rate bound"
        f" {certification['failure_rate_bound']:.3f}; on a second fresh set"
        f" {confirmation['failures']}/{confirmation['trials']} failed"
        f" ({'within' if confirmation['within_bound'] else 'OUTSIDE'} the bound).",
        "",
        *table(
            ("candidate", "failures", "p-value", "failure bound", "certified"),
            ladder_rows(certification),
        ),
        "",
        f"Worst success gap to the expert over the families: {safety['worst_gap']:+.3f}"
        f" ({'within' if safety['within_tolerance_on_every_family'] else 'beyond'} the"
        f" tolerance {safety['tolerance']:g}).",
    ]
    lines += ["", *detection_lines(metrics)]
    for label in _family_order(metrics):
        family = metrics["families"][label]
        learned = "learned on" if family["learned_on"] else "held out"
        lines += [
            "",
            "#" * (level + 1) + f" {label} ({learned}; t' in"
            f" {family['disturbance_time_range_s']} s)",
            "",
        ]
        lines += table(FAMILY_HEADER, family_rows(family))
    return lines


def detection_lines(metrics: dict) -> list[str]:
    """Which signal detects which disturbance: AUROC of each signal's peak after ``t'``
    against its peak before, per family (learner-only trials)."""
    detected = metrics.get("detection") or {}
    names = sorted({name for family in detected.values() for name in family})
    signal = metrics.get("signal")
    compared = "the policy's uncertainty" if signal is None else f"`{signal['compare']}`"
    lines = [
        f"Detection (AUROC after t' against before, learner only; the switch compares {compared}):",
        "",
    ]
    rows = [
        [label, *(fmt((detected[label].get(name) or {}).get("auroc"), ".3f") for name in names)]
        for label in _family_order(metrics)
        if label in detected
    ]
    return lines + table(["family", *names], rows)


def plot_deployable(metrics: dict, path: Path) -> None:
    """Success and learner share per family for every arm (grouped bars)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = _family_order(metrics)
    figure, axes = plt.subplots(2, 1, figsize=(max(8, 1.6 * len(labels)), 8), sharex=True)
    width = 0.8 / len(ARMS)
    positions = np.arange(len(labels))
    for index, arm in enumerate(ARMS):
        arms = [metrics["families"][label]["arms"][arm] for label in labels]
        offset = positions + (index - (len(ARMS) - 1) / 2) * width
        axes[0].bar(offset, [a["success_rate"] for a in arms], width, label=ARM_LABELS[arm])
        axes[1].bar(offset, [a["learner_share"] for a in arms], width)
    axes[0].set_ylabel("success rate")
    axes[0].set_ylim(0, 1.05)
    axes[0].set_title("One deployable switch against the peers' rules, per disturbance family")
    axes[1].set_ylabel("learner share after t'")
    axes[1].set_xticks(positions, [_tick(label, metrics) for label in labels], fontsize=8)
    handles, names = axes[0].get_legend_handles_labels()
    figure.legend(handles, names, loc="lower center", ncol=4, fontsize=8)
    figure.tight_layout(rect=(0, 0.07, 1, 1))  # the legend below the panels, off the bars
    save_figure(figure, path)


def _family_order(metrics: dict) -> list[str]:
    """The families in the config's order (``metrics.json`` sorts its keys)."""
    return list(metrics.get("family_order") or metrics["families"])


def _tick(label: str, metrics: dict) -> str:
    return label + ("" if metrics["families"][label]["learned_on"] else "\n(held out)")
