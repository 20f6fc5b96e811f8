"""The deployable switch's tables and figure, from its metrics."""

from pathlib import Path

import numpy as np

from diagrams.algorithms.certification import ladder_rows
from diagrams.algorithms.records import DeployableArm, SafetyVerdict
from diagrams.algorithms.rules import LOOPS, rules
from diagrams.reports.markdown import fmt, table
from diagrams.runtime.outputs import save_figure


def _arms_in(family: dict) -> list:
    """The registered rules the family's metrics have an arm of, in table order."""
    return [rule for rule in rules() if rule.name in family["arms"]]


def family_rows(family: dict) -> list[list[str]]:
    """Report rows of one family (``FAMILY_HEADER``'s columns)."""
    rows = []
    for rule in _arms_in(family):
        arm = DeployableArm.from_json(family["arms"][rule.name])
        rows.append(
            [
                rule.label,
                fmt(arm.loop, "s"),
                fmt(arm.threshold, ".4g"),
                fmt(arm.success_rate, ".3f"),
                fmt(arm.learner_share, ".3f"),
                fmt(arm.oracle_share, ".3f"),
                fmt(arm.efficiency, ".2f"),
                fmt(arm.takeovers_per_episode, ".2f"),
                fmt(arm.handbacks_per_episode, ".2f"),
                fmt(arm.mean_expert_solves, ".0f"),
                fmt(arm.failure_rate_upper_bound, ".3f"),
            ]
        )
    return rows


FAMILY_HEADER = (
    "arm",
    "loop",
    "threshold",
    "success",
    "learner share",
    "oracle share",
    "efficiency",
    "take-overs / episode",
    "hand-backs / episode",
    "expert solves / episode",
    "failure bound (95%)",
)
"""Columns of a family's table: the learner share is of the steps after t'; the oracle's is
the share of the same trials the learner alone completes; efficiency is their ratio."""


_EXPERT_MODELS = {
    "ToldModel": "told of each change (the paper's setting)",
    "NominalModel": "told nothing, planning with the nominal parameters",
    "IdentifiedModel": "told nothing, identifying the plant online (`IdentifiedModel`)",
}
"""What the deployable study's expert knew, by its ``expert_model`` (older metrics: told)."""


def deployable_report(metrics: dict, level: int = 2) -> list[str]:
    """The report's section on the deployable switch, its heading at markdown ``level``."""
    certification, safety = metrics["certification"], SafetyVerdict.from_json(metrics["safety"])
    confirmation = certification["confirmation"]
    objective = metrics["objective"]
    expert = _EXPERT_MODELS.get(metrics.get("expert_model"), "told of each change")
    lines = [
        "#" * level + " One deployable switch",
        "",
        f"The study's expert: {expert}.",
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
        "The certificate covers the mixture it was calibrated on (its families at their"
        " weights, t' in the study's window); the held-out families below are measured, not"
        " certified.",
        "",
        f"Worst success gap to the expert over the families: {safety.worst_gap:+.3f}"
        f" ({'within' if safety.within_tolerance_on_every_family else 'beyond'} the"
        f" tolerance {safety.tolerance:g}).",
        *criteria_lines(metrics),
        "",
        f"The study's switch: {LOOPS.get(metrics.get('switch_loop'), 'latched')}; its rows"
        " are `mixture CEM` and `mixture CEM, certified (ours)`. Learner share is of the"
        " steps after t'; the oracle's share is the share of the same trials the learner alone"
        " completes (a switch that knew each outcome); efficiency is their ratio.",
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


def criteria_lines(metrics: dict) -> list[str]:
    """Which arms meet the three demands at once: safe on every family, efficient where the
    learner alone mostly succeeds, few take-overs (``metrics.criteria``; none in older
    metrics)."""
    criteria = metrics.get("criteria")
    if not criteria:
        return []
    demands = criteria["demands"]
    arms = criteria["arms"]
    rows = [
        [
            rule.label,
            "yes" if arms[rule.name]["safe"] else "no",
            "yes" if arms[rule.name]["efficient"] else "no",
            "yes" if arms[rule.name]["few_takeovers"] else "no",
            "**yes**" if arms[rule.name]["all"] else "no",
        ]
        for rule in rules()  # the tables' order (the metrics sort their keys)
        if rule.name in arms
    ]
    header = (
        "arm",
        f"success >= expert - {demands['tolerance']:g} everywhere",
        f"efficiency >= {demands['efficiency']:g} where the oracle's share >= "
        f"{demands['oracle_share']:g}",
        f"take-overs <= {demands['takeovers']:g} / episode",
        "all three",
    )
    return ["", *table(header, rows)]


def detection_lines(metrics: dict) -> list[str]:
    """Which signal detects which disturbance: AUROC of each signal's peak after ``t'``
    against its peak before, per family (learner-only trials)."""
    detected = metrics.get("detection") or {}
    names = sorted({name for family in detected.values() for name in family})
    signal = metrics.get("signal")
    compared = "the policy's uncertainty" if signal is None else f"`{signal['compare']}`"
    if metrics.get("switch_loop") in LOOPS:  # ``compared`` is what the study's switch reads
        compared = f"the `{metrics['switch_loop']}` loop's signal"
    lines = [
        f"Detection (AUROC after t' against before, learner only; `compared`: {compared}):",
        "",
    ]
    rows = [
        [label, *(fmt((detected[label].get(name) or {}).get("auroc"), ".3f") for name in names)]
        for label in _family_order(metrics)
        if label in detected
    ]
    return lines + table(["family", *names], rows)


def plot_deployable(metrics: dict, path: Path) -> None:
    """Success, learner share and efficiency per family for every arm (grouped bars; the
    oracle's share as a black tick on the share panel)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = _family_order(metrics)
    figure, axes = plt.subplots(3, 1, figsize=(max(8, 1.6 * len(labels)), 11), sharex=True)
    shown = _arms_in(metrics["families"][labels[0]])
    width = 0.8 / len(shown)
    positions = np.arange(len(labels))
    colours = plt.get_cmap("tab20")  # one colour per arm (tab10 repeats after ten)
    for index, rule in enumerate(shown):
        arms = [
            DeployableArm.from_json(metrics["families"][label]["arms"][rule.name])
            for label in labels
        ]
        offset = positions + (index - (len(shown) - 1) / 2) * width
        colour = colours(index % 20)
        axes[0].bar(offset, [a.success_rate for a in arms], width, label=rule.label, color=colour)
        axes[1].bar(offset, [a.learner_share for a in arms], width, color=colour)
        efficiency = [np.nan if a.efficiency is None else a.efficiency for a in arms]
        axes[2].bar(offset, efficiency, width, color=colour)
    oracle = [metrics["families"][label].get("oracle_share") for label in labels]
    if all(share is not None for share in oracle):
        axes[1].hlines(oracle, positions - 0.45, positions + 0.45, colors="black", label="oracle")
    axes[2].set_ylabel("efficiency (share / oracle's)")
    axes[2].axhline(1.0, color="grey", linewidth=0.8)
    axes[0].set_ylabel("success rate")
    axes[0].set_ylim(0, 1.05)
    axes[0].set_title("One deployable switch against the peers' rules, per disturbance family")
    axes[1].set_ylabel("learner share after t'")
    axes[2].set_xticks(positions, [_tick(label, metrics) for label in labels], fontsize=8)
    handles, names = axes[0].get_legend_handles_labels()
    figure.legend(handles, names, loc="lower center", ncol=4, fontsize=8)
    figure.tight_layout(rect=(0, 0.07, 1, 1))  # the legend below the panels, off the bars
    save_figure(figure, path)


def _family_order(metrics: dict) -> list[str]:
    """The families in the config's order (``metrics.json`` sorts its keys)."""
    return list(metrics.get("family_order") or metrics["families"])


def _tick(label: str, metrics: dict) -> str:
    return label + ("" if metrics["families"][label]["learned_on"] else "\n(held out)")
