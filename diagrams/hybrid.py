"""One rollout of the full loop (plant, policy, expert, switch) under a Drake Simulator.

``HybridRollout`` receives its boxes (the task, the observation, the learner, the expert and
the switch: any systems with the ports ``MakeHybridDiagram`` documents), builds the hybrid
diagram once and runs episodes on fresh contexts: the threshold, the arming time, the policy's
mask seed and the disturbance are all context values, so nothing is rebuilt between rollouts
(CEM runs many). ``MakeHybridRollout`` builds the project's own boxes for a task.

``run`` returns an ``EpisodeResult`` with the paper's quantities: success at ``T``, who drove
each step, the hand-over time, the reward of Algorithm 2 (``paper_reward``: +1 per learner step
after the disturbance, plus ``T`` steps on success; any function of the same arguments may
replace it) and the expert's compute. By default an episode ends early, as a failure, when the
task says so (the cart-pole: the cart leaves the rail, Gym's termination, and the end of any
reward).

What happens at ``t'`` is a ``diagrams.disturbances.Disturbance``.
"""

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from pydrake.systems.analysis import SimulatorConfig
from pydrake.systems.framework import EventStatus, System

from diagrams.builders import MakeHybridDiagram
from diagrams.disturbances import (
    Disturbance,
    NoDisturbance,
    NovelObjectAppears,
    PlantParameterChange,
    RendersNovelObject,
)
from diagrams.expert_models import ExpertModel, make_expert
from diagrams.loop_settings import check_loop_settings
from diagrams.tasks.base import Task
from systems.control.mpc import MpcConfig, SolveStatistics
from systems.policy import BayesianPolicy, PolicyConfig
from systems.switch import EXPERT, LEARNER, SwitchConfig, UncertaintySwitch


@runtime_checkable
class ReportsSolves(Protocol):
    """An expert that records its solves (``DdpMpcController``): the rollout reports them."""

    statistics: SolveStatistics

    def reset_statistics(self) -> None:
        """Forgets the recorded solves."""
        ...


# -- rewards and results --------------------------------------------------------------------


def paper_reward(learner_steps_after: int, steps: int, success: bool) -> float:
    """Algorithm 2's reward: +1 per learner step after ``t'``, plus ``T`` (in steps) on success.

    Args:
        learner_steps_after: Control steps the learner drove from ``t'`` on.
        steps: ``T`` in control steps.
        success: The task's terminal test.
    """
    return float(learner_steps_after + (steps if success else 0))


Reward = Callable[[int, int, bool], float]
"""``(learner_steps_after, steps, success) -> reward`` (``paper_reward``'s signature)."""


@dataclasses.dataclass
class EpisodeResult:
    """What one rollout produced.

    Attributes:
        success: The task's terminal test at ``T``.
        final_state: ``x(T)``.
        reward: The rollout's reward (``HybridRollout.reward``).
        learner_steps_after_disturbance: Control steps on the learner from ``t'`` on.
        steps_after_disturbance: All control steps from ``t'`` on.
        handover_time: When the switch first handed control to the expert (nan if never).
        expert_solve_ms: Wall time the expert spent solving.
        expert_solves: Number of expert solves.
        wall_s: Wall time of the rollout.
        logs: Time, state, control, mode and uncertainty traces (see ``HybridDiagram``).
        takeovers: How often the expert took control (from the mode trace).
        handbacks: How often the learner got it back.
    """

    success: bool
    final_state: np.ndarray
    reward: float
    learner_steps_after_disturbance: int
    steps_after_disturbance: int
    handover_time: float
    expert_solve_ms: float
    expert_solves: int
    wall_s: float
    logs: dict
    takeovers: int = 0
    handbacks: int = 0

    @property
    def learner_share(self) -> float:
        """Share of the executed post-disturbance steps the learner drove (1 if none)."""
        if self.steps_after_disturbance == 0:
            return 1.0
        return self.learner_steps_after_disturbance / self.steps_after_disturbance


# -- the rollout ----------------------------------------------------------------------------


def mode_changes(mode: np.ndarray) -> tuple[int, int]:
    """``(take-overs, hand-backs)`` in a mode trace (it starts with the learner)."""
    trace = np.concatenate([[LEARNER], np.asarray(mode, dtype=float)])
    steps = np.diff(trace)
    return int(np.sum(steps > 0)), int(np.sum(steps < 0))


def termination_monitor(task: Task, plant: System) -> Callable:
    """A Simulator monitor that ends the episode once ``task.termination`` fires."""

    def monitor(root_context) -> EventStatus:
        state = task.state_output(plant).Eval(plant.GetMyContextFromRoot(root_context))
        reason = task.termination(state)
        if reason is not None:
            return EventStatus.ReachedTermination(plant, reason)
        return EventStatus.Succeeded()

    return monitor


def advance_through(simulator, loop, disturbance: Disturbance, duration: float) -> bool:
    """Initialises ``simulator`` and runs it to ``duration``, stopping at ``t'`` to apply the
    disturbance if it interrupts; returns whether the episode ended early (a monitor)."""
    simulator.Initialize()
    if disturbance.interrupts and math.isfinite(disturbance.time) and disturbance.time < duration:
        simulator.AdvanceTo(disturbance.time)
        disturbance.apply(loop, simulator.get_mutable_context())
    simulator.AdvanceTo(duration)
    return simulator.get_context().get_time() < duration - 1e-9


class HybridRollout:
    """Builds the hybrid loop of the given boxes once and runs seeded episodes on it.

    Args:
        task: The task (plant, success test, termination).
        policy: The learner (a ``BayesianPolicy`` or any system with its ports and
            ``set_seed``).
        expert: The expert (a ``DdpMpcController`` or any system with its ports).
        switch: The switch (an ``UncertaintySwitch`` or any system with its ports,
            ``set_threshold``, ``set_arm_time`` and ``handover_time``).
        observation: The observation box (input ``state``, output ``observation``).
        period: The control period (s): the loggers' period and the reward's step.
        simulator_config: Drake's integrator settings (default: the task's).
        with_geometry: Registers the geometry (renderers need it).
        terminate_early: End an episode when ``task.termination`` says so: it is a failure and
            no later step earns reward. Without it a cart-pole learner that throws the cart off
            the rail keeps earning +1 per step while failing, which made "never hand over" the
            reward-optimal threshold.
        reward: The rollout's score (default ``paper_reward``).
        signal: The switching signal's box between the policy and the switch (``None``: the
            policy's uncertainty; see ``MakeHybridDiagram``).
        log_frames: The logs carry the observation's ``frame`` (``MakeHybridDiagram``).
    """

    def __init__(
        self,
        task: Task,
        policy: System,
        expert: System,
        switch: System,
        observation: System,
        period: float,
        simulator_config: SimulatorConfig | None = None,
        with_geometry: bool = False,
        terminate_early: bool = True,
        reward: Reward = paper_reward,
        signal: System | None = None,
        log_frames: bool = False,
    ) -> None:
        self.task = task
        self.simulator_config = simulator_config
        self.policy, self.expert, self.switch = policy, expert, switch
        self.loop = MakeHybridDiagram(
            task,
            policy,
            expert,
            switch,
            observation,
            period,
            with_geometry=with_geometry,
            signal=signal,
            log_frames=log_frames,
        )
        self.period = period
        self.terminate_early = terminate_early
        self.reward = reward

    def run(
        self,
        initial_state: np.ndarray,
        duration: float,
        threshold: float = math.inf,
        disturbance: Disturbance | None = None,
        arm_time: float | None = None,
        policy_seed: int = 0,
    ) -> EpisodeResult:
        """Runs one episode.

        Args:
            initial_state: ``x(0)``.
            duration: ``T`` in seconds.
            threshold: The switch threshold (``inf``: learner only unless non-finite).
            disturbance: What happens at ``t'`` (default none).
            arm_time: When the switch is armed (default: the disturbance time, as in
                Algorithm 2; 0 without a disturbance).
            policy_seed: Seed of the dropout masks.
        """
        disturbance = NoDisturbance() if disturbance is None else disturbance
        if arm_time is None:
            arm_time = disturbance.time if math.isfinite(disturbance.time) else 0.0
        simulator = self._prepare(
            initial_state, threshold, disturbance, arm_time, policy_seed, duration
        )
        start = time.perf_counter()
        ended_early = advance_through(simulator, self.loop, disturbance, duration)
        wall = time.perf_counter() - start
        return self._result(simulator, duration, disturbance, ended_early, wall)

    def _prepare(self, initial_state, threshold, disturbance, arm_time, policy_seed, duration):
        """A Simulator with the episode's values in its context, not yet initialised."""
        loop = self.loop
        simulator = loop.create_simulator(
            initial_state, None, self.simulator_config, initialize=False
        )
        if self.terminate_early:
            simulator.set_monitor(termination_monitor(self.task, loop.plant))
        context = simulator.get_mutable_context()
        switch_context = self.switch.GetMyMutableContextFromRoot(context)
        self.switch.set_threshold(switch_context, threshold)
        self.switch.set_arm_time(switch_context, arm_time)
        self.policy.set_seed(self.policy.GetMyMutableContextFromRoot(context), policy_seed)
        if isinstance(self.expert, ReportsSolves):
            self.expert.reset_statistics()
        if loop.signal is not None and hasattr(loop.signal, "set_episode_end"):
            # A forecast knows when the episode ends (never when t' comes).
            loop.signal.set_episode_end(loop.signal.GetMyMutableContextFromRoot(context), duration)
        if isinstance(loop.observation, RendersNovelObject):
            # No object unless the disturbance brings one (its configure comes after).
            loop.observation.configure_novel_object(context, None, disturbance.time)
        disturbance.configure(loop, context)
        return simulator

    def _result(self, simulator, duration, disturbance, ended_early, wall) -> EpisodeResult:
        logs = self.loop.logs(simulator.get_context())
        final = logs["state"][-1]
        success = self.task.is_success(final) and not ended_early
        control_times = logs["time"][: logs["control"].shape[0]]
        disturbance_time = disturbance.time if math.isfinite(disturbance.time) else 0.0
        after = control_times >= disturbance_time
        learner_after = int(np.sum(logs["mode"][after] == LEARNER))
        steps = int(round(duration / self.period))
        solve_ms = self.expert.statistics.solve_ms if isinstance(self.expert, ReportsSolves) else []
        switch_context = self.switch.GetMyContextFromRoot(simulator.get_context())
        takeovers, handbacks = mode_changes(logs["mode"])
        return EpisodeResult(
            success=success,
            final_state=final,
            reward=self.reward(learner_after, steps, success),
            learner_steps_after_disturbance=learner_after,
            steps_after_disturbance=int(np.sum(after)),  # executed steps (the episode may end)
            handover_time=self.switch.handover_time(switch_context),
            expert_solve_ms=float(np.sum(solve_ms)),
            expert_solves=len(solve_ms),
            wall_s=wall,
            logs=logs,
            takeovers=takeovers,
            handbacks=handbacks,
        )


def MakeHybridRollout(  # noqa: N802 (Drake naming)
    task: Task,
    model: torch.nn.Module,
    policy: PolicyConfig | None = None,
    mpc: MpcConfig | None = None,
    switch: SwitchConfig | None = None,
    observation: System | None = None,
    observation_shape: tuple[int, ...] | None = None,
    learned_controls: Sequence[int] | None = None,
    expert_model: ExpertModel | None = None,
    **rollout_options,
) -> HybridRollout:
    """The project's boxes for ``task``: a ``BayesianPolicy`` of ``model``, the task's
    MPC-DDP expert (``task.make_expert``) and an ``UncertaintySwitch``.

    Args:
        task: The task.
        model: The trained policy network (raw observation -> raw control mean, log variance).
        policy: Policy system settings (its period is the loop's).
        mpc: Expert settings.
        switch: Switch settings (its threshold and arming time are set per run).
            The three must agree on the period and the force limit (ValueError naming each).
        observation: The observation box (default the task's state observation).
        observation_shape: Shape the policy reshapes its observation to (images).
        learned_controls: The task's controls the model supplies (default: all); the expert
            supplies the others throughout (the rally car: the learner steers, the expert
            drives the throttle).
        expert_model: What the expert's model knows (``diagrams.expert_models``; default
            ``task.make_expert``'s expert, which a told disturbance sets): ``IdentifiedModel``
            makes it an ``AdaptiveExpert`` that learns from the switch's control every tick.
        **rollout_options: ``HybridRollout``'s ``simulator_config``, ``with_geometry``,
            ``terminate_early``, ``reward`` and ``signal``.
    """
    policy = PolicyConfig() if policy is None else policy
    mpc = MpcConfig() if mpc is None else mpc
    switch = SwitchConfig() if switch is None else switch
    check_loop_settings(
        period={
            "policy.period": policy.period,
            "mpc.period": mpc.period,
            "switch.period": switch.period,
        },
        force_limit={
            "policy.force_limit": policy.force_limit,
            "mpc.force_limit": mpc.force_limit,
            "switch.force_limit": switch.force_limit,
        },
    )
    observation = task.make_state_observation() if observation is None else observation
    size = observation.GetOutputPort("observation").size()
    switch_box = UncertaintySwitch(switch, task.num_controls, learned_controls)
    learned = len(switch_box.learned_controls)
    learner = BayesianPolicy(model, size, policy, observation_shape, num_controls=learned)
    if expert_model is None:
        expert = task.make_expert(config=mpc)
    else:
        expert = make_expert(task, mpc, expert_model)
    return HybridRollout(
        task,
        learner,
        expert,
        switch_box,
        observation,
        learner.config.period,
        **rollout_options,
    )


__all__ = [
    "Disturbance",
    "EXPERT",
    "EpisodeResult",
    "HybridRollout",
    "LEARNER",
    "MakeHybridRollout",
    "NoDisturbance",
    "NovelObjectAppears",
    "PlantParameterChange",
    "advance_through",
    "paper_reward",
    "termination_monitor",
]
