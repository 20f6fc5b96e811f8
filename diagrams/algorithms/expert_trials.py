"""Seeded trials of the expert alone: ``RolloutSpec``s in, ``ExpertOutcome``s out.

A trial is a ``RolloutSpec`` (its start, ``t'`` and disturbance drawn from its own seed by
``rollout_draws``, exactly as the threshold studies draw theirs) run on an ``ExpertRollout``
by an ``ExpertWorker``; ``RolloutPool(factory, workers, worker=ExpertWorker)`` runs many.
``make_expert_rollout`` is the picklable factory: a task's plant and its expert (an
``ExpertConfig``: told, nominal or identifying the plant online). ``identification_time`` is
how long an adaptive expert's estimate took to settle within a tolerance of the truth.

A hand-over trial (``make_handover_rollout``, ``HandoverWorker``) puts the expert behind a
trained learner in the hybrid loop: the learner drives from the start and the expert, idle
until then, takes over at ``t'`` (threshold 0, armed at ``t'``) from whatever state the
learner left, the plant changing at that moment.
"""

import dataclasses

import numpy as np

from diagrams.expert_models import ExpertConfig, make_expert
from diagrams.expert_rollout import ExpertRollout
from diagrams.hybrid import HybridRollout, MakeHybridRollout
from diagrams.runtime.pool import RolloutSpec, rollout_draws, run_spec
from diagrams.tasks.base import Task
from systems.control.mpc import DdpMpcController, MpcConfig
from systems.learning.checkpoints import load_checkpoint
from systems.policy import PolicyConfig
from systems.switch import SwitchConfig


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


def _settled(task: Task, logs: dict, disturbance) -> float | None:
    """``identification_time`` from ``t'`` of a rollout whose logs hold the expert's
    estimate (``None`` when they hold none)."""
    if "model_parameters" not in logs:
        return None
    truth = _true_parameters(task, disturbance)
    start = disturbance.time if np.isfinite(disturbance.time) else logs["time"][0]
    return identification_time(logs["time"], logs["model_parameters"], truth, start)


def _outcome(success, ended_early, disturbance, final_state, solves: dict, iterations, logs, task):
    """The ``ExpertOutcome`` of a rollout (``solves``: the expert's ``SolveStatistics``)."""
    iterations = np.asarray(iterations if len(iterations) else [0])
    return ExpertOutcome(
        success=bool(success),
        ended_early=bool(ended_early),
        disturbance_time=float(disturbance.time),
        final_state=tuple(float(v) for v in final_state),
        restarts=int(solves.get("restarts", 0)),
        mean_iterations=float(np.mean(iterations)),
        max_iterations=int(np.max(iterations)),
        time_cap_hits=int(solves.get("time_cap_hits", 0)),
        tick_ms=tuple(solves.get("solve_ms", ())),
        identification_time=_settled(task, logs, disturbance),
    )


class ExpertWorker:
    """Runs ``RolloutSpec``s on an ``ExpertRollout`` built by ``factory`` (once per process)."""

    def __init__(self, factory) -> None:
        self.rollout = factory()

    def __call__(self, spec: RolloutSpec) -> ExpertOutcome:
        start, disturbance, _ = rollout_draws(self.rollout.task, spec)
        episode = self.rollout.run(start, spec.duration, disturbance)
        solves = episode.solves | {"solve_ms": episode.solve_ms}
        return _outcome(
            episode.success,
            episode.ended_early,
            disturbance,
            episode.final_state,
            solves,
            episode.iterations,
            episode.logs,
            self.rollout.task,
        )


def make_handover_rollout(
    task: Task, expert: ExpertConfig, checkpoint: str, policy: PolicyConfig
) -> HybridRollout:
    """The hybrid loop of a hand-over trial: the learner of ``checkpoint`` (``policy``'s
    settings) and ``expert``; the switch hands over at the first tick of ``t'`` when run with
    threshold 0 (``RolloutSpec.threshold``)."""
    model, _ = load_checkpoint(checkpoint)
    mpc = expert.mpc
    switch = SwitchConfig(period=mpc.period, force_limit=mpc.force_limit)
    return MakeHybridRollout(task, model, policy, mpc, switch, expert_model=expert.model)


class HandoverWorker:
    """Runs hand-over ``RolloutSpec``s on the ``HybridRollout`` ``factory`` builds."""

    def __init__(self, factory) -> None:
        self.rollout = factory()

    def __call__(self, spec: RolloutSpec) -> ExpertOutcome:
        result, disturbance = run_spec(self.rollout, spec)
        statistics = self.rollout.expert.statistics
        solves = statistics.summary() | {"solve_ms": list(statistics.solve_ms)}
        ended_early = result.logs["time"][-1] < spec.duration - 1e-9
        return _outcome(
            result.success,
            ended_early,
            disturbance,
            result.final_state,
            solves,
            statistics.iterations,
            result.logs,
            self.rollout.task,
        )
