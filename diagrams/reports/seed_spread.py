"""How much a job's arms move with the training run: the spread of each arm over training seeds.

A job run once per training seed (the same demonstrations, CEM draws and evaluation trials; only
the network's initialisation, split, shuffling and masks change) gives one ``metrics.json`` per
seed. ``seed_spread`` summarises every arm's success rate and learner share over them (values,
mean, min, max): the per-scenario arms of the paper's study and, where the job ran it, every arm
of the deployable study per family, with the deployable switch's worst gap to the expert and its
certification per seed.
"""

from collections.abc import Sequence

import numpy as np

from diagrams.reports.markdown import fmt, table

SCENARIO_ARMS = ("learned", "learner_only", "expert_only", "sweep_best")
"""The per-scenario study's arms summarised over seeds."""

FIGURES = ("success_rate", "learner_share")
"""The figures summarised per arm."""

DEPLOYABLE_FIGURES = (*FIGURES, "efficiency", "takeovers_per_episode")
"""The figures summarised per arm of the deployable study (efficiency: ``None`` where the
oracle's share is 0)."""


def _spread(values: Sequence[float | None]) -> dict:
    """Values, mean, min and max (over the values that are not ``None``; all ``None``: the
    summaries are ``None`` too)."""
    present = np.asarray([v for v in values if v is not None], dtype=float)
    summary = (
        {"mean": None, "min": None, "max": None}
        if present.size == 0
        else {
            "mean": float(present.mean()),
            "min": float(present.min()),
            "max": float(present.max()),
        }
    )
    return {"values": [None if v is None else float(v) for v in values], **summary}


def _arms_spread(arm_sets: Sequence[dict], names: Sequence[str], figures=FIGURES) -> dict:
    return {
        name: {figure: _spread([arms[name].get(figure) for arms in arm_sets]) for figure in figures}
        for name in names
    }


def seed_spread(seeds: Sequence[int], runs: Sequence[dict]) -> dict:
    """The spread of every arm over ``runs`` (one job ``metrics`` per training seed).

    Raises:
        ValueError: the runs do not cover the same scenarios or families.
    """
    if len(seeds) != len(runs) or not runs:
        raise ValueError("seed_spread needs one run per seed and at least one run")
    masses = list(runs[0]["scenarios"])
    if any(list(run["scenarios"]) != masses for run in runs):
        raise ValueError("seed_spread: the runs' scenarios differ")
    spread = {
        "training_seeds": list(seeds),
        "scenarios": {
            mass: _arms_spread([run["scenarios"][mass]["arms"] for run in runs], SCENARIO_ARMS)
            for mass in masses
        },
    }
    if all("deployable" in run for run in runs):
        spread["deployable"] = _deployable_spread([run["deployable"] for run in runs])
    return spread


def _deployable_spread(studies: Sequence[dict]) -> dict:
    labels = list(studies[0]["families"])
    if any(list(study["families"]) != labels for study in studies):
        raise ValueError("seed_spread: the runs' deployable families differ")
    arms = list(studies[0]["families"][labels[0]]["arms"])
    return {
        "families": {
            label: _arms_spread(
                [study["families"][label]["arms"] for study in studies], arms, DEPLOYABLE_FIGURES
            )
            for label in labels
        },
        "meets_all_demands": {
            arm: [
                ((study.get("criteria") or {}).get("arms") or {}).get(arm, {}).get("all")
                for study in studies
            ]
            for arm in arms
        },
        "worst_gap": _spread([study["safety"]["worst_gap"] for study in studies]),
        "within_tolerance_on_every_family": [
            study["safety"]["within_tolerance_on_every_family"] for study in studies
        ],
        "chosen_threshold": _spread(
            [study["certification"]["chosen_threshold"] for study in studies]
        ),
        "confirmation_within_bound": [
            study["certification"]["confirmation"]["within_bound"] for study in studies
        ],
    }


def _cell(spread: dict | None, spec: str) -> str:
    if spread is None or spread.get("mean") is None:
        return fmt(None)
    return f"{fmt(spread['mean'], spec)} [{fmt(spread['min'], spec)}, {fmt(spread['max'], spec)}]"


def _deployable_spread_lines(deployable: dict) -> list[str]:
    """Each deployable arm's efficiency and take-overs per family over the seeds, and whether
    it met the three demands in each seed's run."""
    rows = [
        [
            label,
            arm,
            _cell(f.get("efficiency"), ".2f"),
            _cell(f.get("takeovers_per_episode"), ".2f"),
        ]
        for label, arms in deployable["families"].items()
        for arm, f in arms.items()
    ]
    lines = table(["family", "arm", "efficiency: mean [min, max]", "take-overs / episode"], rows)
    demands = deployable.get("meets_all_demands") or {}
    if demands:
        rows = [[arm, ", ".join(fmt(v) for v in seeds)] for arm, seeds in demands.items()]
        lines += ["", *table(["arm", "meets all three demands, per seed"], rows)]
    return lines


def spread_lines(spread: dict, level: int = 2) -> list[str]:
    """The report's section: each arm's mean [min, max] over the seeds."""
    seeds = ", ".join(str(seed) for seed in spread["training_seeds"])
    lines = ["#" * level + f" Spread over training seeds {seeds}", ""]
    header = ["case", "arm", "success: mean [min, max]", "learner share: mean [min, max]"]
    rows = [
        [
            f"cart mass {mass}",
            arm,
            _cell(f["success_rate"], ".3f"),
            _cell(f["learner_share"], ".3f"),
        ]
        for mass, arms in spread["scenarios"].items()
        for arm, f in arms.items()
    ]
    deployable = spread.get("deployable")
    if deployable:
        rows += [
            [label, arm, _cell(f["success_rate"], ".3f"), _cell(f["learner_share"], ".3f")]
            for label, arms in deployable["families"].items()
            for arm, f in arms.items()
        ]
    lines += table(header, rows)
    if deployable:
        lines += ["", *_deployable_spread_lines(deployable)]
    if deployable:
        lines += [
            "",
            f"Deployable switch: worst success gap to the expert"
            f" {_cell(deployable['worst_gap'], '+.3f')}; within the tolerance on every family:"
            f" {deployable['within_tolerance_on_every_family']}; certified threshold"
            f" {_cell(deployable['chosen_threshold'], '.4g')}; second fresh set within the"
            f" bound: {deployable['confirmation_within_bound']}.",
        ]
    return lines
