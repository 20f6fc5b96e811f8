"""One rollout of the full loop (plant, policy, expert, switch) under a Drake Simulator.

``HybridRollout`` builds the hybrid diagram once and runs episodes on fresh contexts: the
threshold, the arming time, the policy's mask seed and the cart mass are all context values, so
nothing is rebuilt between rollouts (CEM runs many). ``run`` returns an ``EpisodeResult`` with
the paper's quantities: success at ``T``, who drove each step, the hand-over time, the reward of
Algorithm 2 (+1 per learner step after the disturbance, plus ``T`` steps on success) and the
expert's compute. By default an episode ends early, as a failure, when the cart leaves the rail
(``|x| >= 2.4``): Gym's termination, and the end of any reward.
"""

import dataclasses
import math
import time

import numpy as np
import torch
from pydrake.systems.framework import EventStatus

from diagrams.builders import (
    SUCCESS_X_LIMIT,
    MakeCartPoleHybridDiagram,
    SimulationConfig,
    is_success,
)
from systems.control.mpc import DdpMpcController, MpcConfig
from systems.perception.novel_object import NovelObjectSpec
from systems.plants.cartpole import CartPoleParams
from systems.policy import BayesianPolicy, CartPoleStateObservation, PolicyConfig
from systems.switch import EXPERT, LEARNER, SwitchConfig, UncertaintySwitch


@dataclasses.dataclass
class Disturbance:
    """What happens at ``time`` (s; ``inf``: nothing happens).

    Attributes:
        time: ``t'``.
        cart_mass: The cart mass from ``t'`` on (kg); ``None`` keeps it.
        novel_object: An object that appears in the camera's view at ``t'`` (the observation
            box must be a ``CartPoleCameraObservation`` with a novel object); ``None``: none.
    """

    time: float = math.inf
    cart_mass: float | None = None
    novel_object: NovelObjectSpec | None = None


@dataclasses.dataclass
class EpisodeResult:
    """What one rollout produced.

    Attributes:
        success: The paper's terminal test at ``T``.
        final_state: ``x(T)``.
        reward: Algorithm 2's reward: learner steps after the disturbance (+ steps on success).
        learner_steps_after_disturbance: Control steps on the learner from ``t'`` on.
        steps_after_disturbance: All control steps from ``t'`` on.
        handover_time: When the switch latched to the expert (nan if never).
        expert_solve_ms: Wall time the expert spent solving.
        expert_solves: Number of expert solves.
        wall_s: Wall time of the rollout.
        logs: Time, state, control, mode and uncertainty traces (see ``HybridCartPoleDiagram``).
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

    @property
    def learner_share(self) -> float:
        """Share of the executed post-disturbance steps the learner drove (1 if none)."""
        if self.steps_after_disturbance == 0:
            return 1.0
        return self.learner_steps_after_disturbance / self.steps_after_disturbance


class HybridRollout:
    """Builds the hybrid cart-pole loop once and runs seeded episodes on it.

    Args:
        model: The trained policy network (raw observation -> raw force mean, log variance).
        policy: Policy system settings.
        mpc: Expert settings.
        switch: Switch settings (its threshold and arming time are overridden per run).
        plant: True plant parameters (nominal; the disturbance changes the cart mass).
        simulation: Integrator settings.
        expert_knows_disturbance: Whether the expert's internal model gets the new cart mass at
            the disturbance (an adaptive expert) or keeps the nominal one.
        observation: The observation box (default the full state with sin/cos).
        observation_shape: Shape the policy reshapes its observation to (images).
        with_geometry: Registers the geometry (renderers need it).
        terminate_off_rail: End an episode when the cart leaves the rail (``|x| >= 2.4``, as
            Gym terminates): it is a failure and no later step earns reward. Without it a
            learner that throws the cart off keeps earning +1 per step while failing, which
            made "never hand over" the reward-optimal threshold.
    """

    def __init__(
        self,
        model: torch.nn.Module,
        policy: PolicyConfig | None = None,
        mpc: MpcConfig | None = None,
        switch: SwitchConfig | None = None,
        plant: CartPoleParams | None = None,
        simulation: SimulationConfig | None = None,
        expert_knows_disturbance: bool = False,
        observation=None,
        observation_shape: tuple[int, ...] | None = None,
        with_geometry: bool = False,
        terminate_off_rail: bool = True,
    ) -> None:
        self.plant_params = CartPoleParams() if plant is None else plant
        self.simulation = SimulationConfig() if simulation is None else simulation
        self.expert_knows_disturbance = expert_knows_disturbance
        observation = CartPoleStateObservation() if observation is None else observation
        size = observation.GetOutputPort("observation").size()
        self.policy = BayesianPolicy(model, size, policy, observation_shape)
        self.expert = DdpMpcController(mpc, self.plant_params)
        self.switch = UncertaintySwitch(switch)
        self.loop = MakeCartPoleHybridDiagram(
            self.policy,
            self.expert,
            self.switch,
            observation,
            self.plant_params,
            self.policy.config.period,
            with_geometry=with_geometry,
        )
        self.period = self.policy.config.period
        self.terminate_off_rail = terminate_off_rail

    def _off_rail_monitor(self, root_context) -> EventStatus:
        """Ends the episode once the cart is off the rail (``|x| >= 2.4``, Gym's termination)."""
        state = self.loop.plant.get_state_output_port().Eval(
            self.loop.plant.GetMyContextFromRoot(root_context)
        )
        if not abs(state[0]) < SUCCESS_X_LIMIT:  # also catches nan
            return EventStatus.ReachedTermination(self.loop.plant, "the cart left the rail")
        return EventStatus.Succeeded()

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
            disturbance: The cart-mass change (default none).
            arm_time: When the switch is armed (default: the disturbance time, as in
                Algorithm 2; 0 without a disturbance).
            policy_seed: Seed of the dropout masks.
        """
        disturbance = Disturbance() if disturbance is None else disturbance
        if arm_time is None:
            arm_time = disturbance.time if math.isfinite(disturbance.time) else 0.0
        loop = self.loop
        simulator = loop.create_simulator(initial_state, None, self.simulation, initialize=False)
        if self.terminate_off_rail:
            simulator.set_monitor(self._off_rail_monitor)
        context = simulator.get_mutable_context()
        switch_context = self.switch.GetMyMutableContextFromRoot(context)
        self.switch.set_threshold(switch_context, threshold)
        self.switch.set_arm_time(switch_context, arm_time)
        self.policy.set_seed(self.policy.GetMyMutableContextFromRoot(context), policy_seed)
        self.expert.reset_statistics()
        observation = loop.observation
        if disturbance.novel_object is not None or hasattr(observation, "configure_novel_object"):
            if not hasattr(observation, "configure_novel_object"):
                raise ValueError(
                    "Disturbance.novel_object needs an observation box that renders one "
                    f"(CartPoleCameraObservation), got {type(observation).__name__}"
                )
            observation.configure_novel_object(context, disturbance.novel_object, disturbance.time)
        start = time.perf_counter()
        simulator.Initialize()
        mass_changes = disturbance.cart_mass is not None
        if mass_changes and math.isfinite(disturbance.time) and disturbance.time < duration:
            simulator.AdvanceTo(disturbance.time)
            loop.plant.set_cart_mass(
                loop.plant.GetMyMutableContextFromRoot(context), disturbance.cart_mass
            )
            if self.expert_knows_disturbance:
                self.expert.set_model_parameters(
                    self.expert.GetMyMutableContextFromRoot(context),
                    cart_mass=disturbance.cart_mass,
                )
        simulator.AdvanceTo(duration)
        left_rail = simulator.get_context().get_time() < duration - 1e-9
        wall = time.perf_counter() - start
        logs = loop.logs(simulator.get_context())
        final = logs["state"][-1]
        success = is_success(final) and not left_rail
        control_times = logs["time"][: logs["control"].size]
        disturbance_time = disturbance.time if math.isfinite(disturbance.time) else 0.0
        after = control_times >= disturbance_time
        learner_after = int(np.sum(logs["mode"][after] == LEARNER))
        steps = int(round(duration / self.period))
        reward = learner_after + (steps if success else 0)
        statistics = self.expert.statistics
        return EpisodeResult(
            success=success,
            final_state=final,
            reward=float(reward),
            learner_steps_after_disturbance=learner_after,
            steps_after_disturbance=int(np.sum(after)),  # executed steps (the episode may end)
            handover_time=self.switch.handover_time(switch_context),
            expert_solve_ms=float(np.sum(statistics.solve_ms)),
            expert_solves=len(statistics.solve_ms),
            wall_s=wall,
            logs=logs,
        )


__all__ = ["Disturbance", "EpisodeResult", "EXPERT", "HybridRollout", "LEARNER"]
