"""Seeded trials of the expert alone: ``RolloutSpec``s in, ``ExpertOutcome``s out.

A trial is a ``RolloutSpec`` (its start, ``t'`` and disturbance drawn from its own seed by
``rollout_draws``, exactly as the threshold studies draw theirs) run on an ``ExpertRollout``
by an ``ExpertWorker``; ``RolloutPool(factory, workers, worker=ExpertWorker)`` runs many.
``make_expert_rollout`` is the picklable factory: a task's plant and its expert (an
``ExpertConfig``: told, nominal or identifying the plant online). ``identification_time`` is
how long an adaptive expert's estimate took to settle within a tolerance of the truth.
"""

import dataclasses

import numpy as np

from diagrams.expert_models import ExpertConfig, make_expert
from diagrams.expert_rollout import ExpertRollout
from diagrams.runtime.pool import RolloutSpec, rollout_draws
from diagrams.tasks.base import Task
from systems.control.mpc import DdpMpcController, MpcConfig


@dataclasses.dataclass(frozen=True)
class ExpertOutcome:
    """What the recovery study keeps of an expert-alone trial.

    Attributes (the wall-clock ones are listed in ``EXPERT_TIMING_FIELDS``):
        success: The task's terminal test at ``T``.
        ended_early: The task's termination fired (the cart left the rail).
        disturbance_time: ``t'``.
        final_state: ``x(T)``.
        restarts: Ticks that re-solved from candidate guesses.
        mean_iterations: DDP iterations per tick, averaged over the episode.
        max_iterations: The most iterations of one tick.
        time_cap_hits: Ticks stopped by the wall-time cap (their decision depends on the load).
        tick_ms: Wall time of every tick (ms).
        identification_time: Seconds from ``t'`` until the expert's estimate stayed within
            ``IDENTIFICATION_TOLERANCE`` of the true parameters (``inf``: not by ``T``;
            ``None``: the expert identifies nothing).
    """

    success: bool
    ended_early: bool
    disturbance_time: float
    final_state: tuple[float, ...]
    restarts: int
    mean_iterations: float
    max_iterations: int
    time_cap_hits: int
    tick_ms: tuple[float, ...]
    identification_time: float | None = None

    def to_dict(self) -> dict:
        """Plain-dict form without the wall-clock fields: what ``metrics.json`` keeps."""
        data = dataclasses.asdict(self)
        for name in EXPERT_TIMING_FIELDS:
            data.pop(name)
        data["final_state"] = list(self.final_state)
        return data


EXPERT_TIMING_FIELDS = ("tick_ms", "time_cap_hits")
"""``ExpertOutcome`` fields that depend on the machine's speed."""


def fixed_one_iteration_expert() -> MpcConfig:
    """The paper's real-time expert: one DDP iteration per tick, never a restart."""
    return MpcConfig(
        max_iterations_per_tick=1, restart_on_model_change=False, restart_on_stall=False
    )


IDENTIFICATION_TOLERANCE = 0.05
"""An estimate counts as identified when every parameter is within 5% of the truth."""


def make_expert_rollout(task: Task, expert: ExpertConfig | MpcConfig) -> ExpertRollout:
    """The expert alone on ``task``: ``expert`` (an ``MpcConfig`` alone: a
    ``DdpMpcController`` on ``task.expert_model()``, told of changes)."""
    if isinstance(expert, MpcConfig):
        return ExpertRollout(task, DdpMpcController(task.expert_model(), expert), expert.period)
    return ExpertRollout(task, make_expert(task, expert.mpc, expert.model), expert.mpc.period)


def identification_time(
    times: np.ndarray, estimates: np.ndarray, truth: np.ndarray, start: float
) -> float:
    """Seconds from ``start`` until ``estimates`` (``(T, p)`` at ``times``) last entered
    ``IDENTIFICATION_TOLERANCE`` of ``truth`` and stayed there (``inf``: never, or not at the
    end)."""
    error = np.max(np.abs(estimates - truth) / np.abs(truth), axis=1)
    after = times >= start
    outside = np.flatnonzero(after & ~(error <= IDENTIFICATION_TOLERANCE))
    if not np.any(after) or (outside.size and outside[-1] == len(times) - 1):
        return float("inf")
    first = outside[-1] + 1 if outside.size else int(np.flatnonzero(after)[0])
    return float(max(times[first] - start, 0.0))


def _true_parameters(task: Task, disturbance) -> np.ndarray:
    """The plant's parameters after ``disturbance`` (the nominal ones where it sets none)."""
    names = task.parameter_names
    truth = np.array(task.expert_model().default_parameters(), dtype=float)
    for name, value in getattr(disturbance, "values", {}).items():
        truth[names.index(name)] = value
    return truth


class ExpertWorker:
    """Runs ``RolloutSpec``s on an ``ExpertRollout`` built by ``factory`` (once per process)."""

    def __init__(self, factory) -> None:
        self.rollout = factory()

    def __call__(self, spec: RolloutSpec) -> ExpertOutcome:
        start, disturbance, _ = rollout_draws(self.rollout.task, spec)
        episode = self.rollout.run(start, spec.duration, disturbance)
        iterations = np.asarray(episode.iterations if episode.iterations else [0])
        settled = None
        if "model_parameters" in episode.logs:
            truth = _true_parameters(self.rollout.task, disturbance)
            logs = episode.logs
            start_time = disturbance.time if np.isfinite(disturbance.time) else logs["time"][0]
            settled = identification_time(logs["time"], logs["model_parameters"], truth, start_time)
        return ExpertOutcome(
            success=episode.success,
            ended_early=episode.ended_early,
            disturbance_time=float(disturbance.time),
            final_state=tuple(float(v) for v in episode.final_state),
            restarts=int(episode.solves.get("restarts", 0)),
            mean_iterations=float(np.mean(iterations)),
            max_iterations=int(np.max(iterations)),
            time_cap_hits=int(episode.solves.get("time_cap_hits", 0)),
            tick_ms=tuple(episode.solve_ms),
            identification_time=settled,
        )
