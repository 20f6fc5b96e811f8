"""Typed result records: what the studies write into ``metrics.json`` and the reports read.

Each record is a frozen dataclass whose field names are the metric names: the study that
produces a figure builds the record and serialises it (``to_json``, the same JSON the metrics
files have always held), and a report reads it back (``from_json``), so a metric has one name
in one place. ``from_json`` tolerates a record written before a field existed (the field reads
``None``, which the tables show as ``-``) and ignores entries it does not know.
"""

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any, Self


class Record:
    """A mixin for the result dataclasses: JSON out and back."""

    def to_json(self) -> dict[str, Any]:
        """The record as the metrics hold it (field name -> value)."""
        return {field.name: getattr(self, field.name) for field in dataclasses.fields(self)}

    @classmethod
    def from_json(cls, data: Mapping[str, Any] | None) -> Self:
        """The record in ``data`` (a missing field reads ``None``; unknown entries are
        ignored); ``None`` or a non-mapping reads as a record of ``None``s."""
        data = data if isinstance(data, Mapping) else {}
        return cls(**{field.name: data.get(field.name) for field in dataclasses.fields(cls)})


@dataclasses.dataclass(frozen=True)
class ArmSummary(Record):
    """One threshold on a block of seeded trials (``evaluate_thresholds``'s row).

    Attributes:
        threshold: The switching threshold (``inf``: the learner alone).
        trials: Trials in the block.
        success_rate: Share of trials that succeed at ``T``.
        learner_share: Mean share of the post-``t'`` steps the learner drove.
        mean_reward: Mean reward (the rollout's objective).
        failures: Trials that failed.
        handover_fraction: Share of trials that handed over from ``t'`` on.
        context_switches: Mean learner-to-expert switches per episode from ``t'`` on.
        mean_expert_solves: Mean expert solves per episode.
        median_handover_delay_s: Median hand-over delay after ``t'`` (``None``: none handed
            over).
        mean_expert_solve_ms: Mean expert solve time per episode (wall clock).
        takeovers_per_episode: Mean times the expert took control, over the whole episode.
        handbacks_per_episode: Mean times the learner got it back.
    """

    threshold: float | None = None
    trials: int | None = None
    success_rate: float | None = None
    learner_share: float | None = None
    mean_reward: float | None = None
    failures: int | None = None
    handover_fraction: float | None = None
    context_switches: float | None = None
    mean_expert_solves: float | None = None
    median_handover_delay_s: float | None = None
    mean_expert_solve_ms: float | None = None
    takeovers_per_episode: float | None = None
    handbacks_per_episode: float | None = None


@dataclasses.dataclass(frozen=True)
class ScenarioArm(Record):
    """One arm of the paper's per-scenario study (``metrics.scenarios.<m>.arms.<arm>``).

    Attributes: as ``ArmSummary``'s of the same names.
    """

    threshold: float | None = None
    success_rate: float | None = None
    learner_share: float | None = None
    mean_reward: float | None = None
    median_handover_delay_s: float | None = None
    handover_fraction: float | None = None

    @classmethod
    def of(cls, summary: ArmSummary) -> Self:
        """The scenario table's part of ``summary``."""
        return cls(**{f.name: getattr(summary, f.name) for f in dataclasses.fields(cls)})


@dataclasses.dataclass(frozen=True)
class DeployableArm(Record):
    """One switching rule on one family of the deployable study
    (``metrics.deployable.families.<label>.arms.<rule>``).

    Attributes:
        failure_rate_upper_bound: Clopper-Pearson 95% upper bound on its failure rate.
        oracle_share: The hindsight oracle's learner share on the same trials: the share of
            them the learner alone completes.
        efficiency: ``learner_share / oracle_share`` (``None`` where the oracle's share is 0).
        loop: The loop its switch ran in (``diagrams.algorithms.rules.LOOPS``).
        others: As ``ArmSummary``'s of the same names.
    """

    threshold: float | None = None
    trials: int | None = None
    failures: int | None = None
    success_rate: float | None = None
    learner_share: float | None = None
    context_switches: float | None = None
    mean_expert_solves: float | None = None
    median_handover_delay_s: float | None = None
    takeovers_per_episode: float | None = None
    handbacks_per_episode: float | None = None
    failure_rate_upper_bound: float | None = None
    oracle_share: float | None = None
    efficiency: float | None = None
    loop: str | None = None

    @classmethod
    def of(cls, summary: ArmSummary, **extra) -> Self:
        """The deployable table's part of ``summary``, with the fields ``extra`` names
        (its failure bound, the oracle's share, its efficiency, its loop)."""
        names = [f.name for f in dataclasses.fields(cls) if f.name not in extra]
        values = {name: getattr(summary, name) for name in names}
        return cls(**values, **extra)


@dataclasses.dataclass(frozen=True)
class CemSummary(Record):
    """A CEM run as the metrics keep it.

    Attributes:
        mu0: The data-driven initial mean.
        sigma0: The initial standard deviation.
        mu: The final mean (the learned threshold).
        sigma: The final standard deviation.
        converged_episode: The first episode with ``sigma <= sigma0 / 5`` (``None``: never).
        sigma_shrink: ``sigma0 / sigma``.
        episodes: Per episode its draws, elites and distribution (CEM's history).
    """

    mu0: float | None = None
    sigma0: float | None = None
    mu: float | None = None
    sigma: float | None = None
    converged_episode: int | None = None
    sigma_shrink: float | None = None
    episodes: Sequence[Mapping[str, Any]] | None = None


@dataclasses.dataclass(frozen=True)
class SafetyVerdict(Record):
    """The deployable switch's success against the expert's, per family.

    Attributes:
        tolerance: The allowed shortfall.
        success_minus_expert: Family label -> the switch's success minus the expert's.
        worst_gap: The smallest of those.
        within_tolerance_on_every_family: Every gap at least ``-tolerance``.
    """

    tolerance: float | None = None
    success_minus_expert: Mapping[str, float] | None = None
    worst_gap: float | None = None
    within_tolerance_on_every_family: bool | None = None
