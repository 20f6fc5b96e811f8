"""One rollout of the expert alone (plant and MPC-DDP expert) under a Drake Simulator.

``ExpertRollout`` closes the loop between a task's plant and an expert (``MakeClosedLoopDiagram``)
once and runs seeded episodes on fresh contexts, with a ``Disturbance`` at ``t'`` exactly as
``HybridRollout`` applies it (the same ``advance_through`` and ``termination_monitor``). It is
what measures the safety net itself: every threshold study compares the switch against the
expert's own success.
"""

import dataclasses
import math

import numpy as np
from pydrake.systems.analysis import SimulatorConfig
from pydrake.systems.framework import System

from diagrams.builders import MakeClosedLoopDiagram
from diagrams.disturbances import Disturbance, NoDisturbance
from diagrams.hybrid import ReportsSolves, advance_through, termination_monitor
from diagrams.tasks.base import Task


@dataclasses.dataclass
class ExpertEpisode:
    """What one expert-alone rollout produced.

    Attributes:
        success: The task's terminal test at ``T`` (and no early termination).
        final_state: ``x(T)`` (or at the termination).
        ended_early: The task's termination test fired before ``T``.
        solves: The expert's solve summary (``SolveStatistics.summary``; wall-clock fields
            included) or ``{}`` if the expert records none.
        iterations: DDP iterations per tick (empty if not recorded).
        solve_ms: Wall time per tick (ms; empty if not recorded).
        logs: Time, state and control traces.
    """

    success: bool
    final_state: np.ndarray
    ended_early: bool
    solves: dict
    iterations: list[int]
    solve_ms: list[float]
    logs: dict


class ExpertRollout:
    """Builds the expert's closed loop once and runs seeded episodes on it.

    Args:
        task: The task (plant, success test, termination).
        expert: Any system with an input port ``state`` and an output port ``control``
            (``DdpMpcController``), with ``set_model_parameters`` if a disturbance tells it.
        period: The loggers' period (s; the control period).
        simulator_config: Drake's integrator settings (default: the task's).
        terminate_early: End an episode as a failure when ``task.termination`` fires.
    """

    def __init__(
        self,
        task: Task,
        expert: System,
        period: float,
        simulator_config: SimulatorConfig | None = None,
        terminate_early: bool = True,
    ) -> None:
        self.task = task
        self.expert = expert
        self.period = period
        self.simulator_config = simulator_config
        self.terminate_early = terminate_early
        self.loop = MakeClosedLoopDiagram(task, expert, period)
        self.plant = self.loop.plant  # what a disturbance acts on: task, plant, expert
        self.observation = None

    def run(
        self, initial_state: np.ndarray, duration: float, disturbance: Disturbance | None = None
    ) -> ExpertEpisode:
        """Runs one episode from ``initial_state`` for ``duration`` s."""
        if not (math.isfinite(duration) and duration > 0):
            raise ValueError(f"duration must be finite and > 0, got {duration}")
        disturbance = NoDisturbance() if disturbance is None else disturbance
        simulator = self.loop.create_simulator(
            initial_state, None, self.simulator_config, initialize=False
        )
        if self.terminate_early:
            simulator.set_monitor(termination_monitor(self.task, self.plant))
        recorded = isinstance(self.expert, ReportsSolves)
        if recorded:
            self.expert.reset_statistics()
        disturbance.configure(self, simulator.get_mutable_context())
        ended_early = advance_through(simulator, self, disturbance, duration)
        logs = self.loop.logs(simulator.get_context())
        final = logs["state"][-1]
        statistics = self.expert.statistics if recorded else None
        return ExpertEpisode(
            success=bool(self.task.is_success(final) and not ended_early),
            final_state=final,
            ended_early=ended_early,
            solves=statistics.summary() if recorded else {},
            iterations=list(statistics.iterations) if recorded else [],
            solve_ms=list(statistics.solve_ms) if recorded else [],
            logs=logs,
        )
