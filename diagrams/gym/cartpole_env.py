"""The cart-pole swing-up as a Gymnasium environment, and the switch's expert fallback as a
Gymnasium wrapper.

``CartPoleSwingUpEnv`` is a ``pydrake.gym.DrakeGymEnv`` over the project's own diagram: the
``CartPolePlant`` behind a ``Saturation`` at the force limit, and the task's state observation
``[x, xdot, sin theta, cos theta, thetadot]`` or the camera job's stacked frames
(``CartPoleCameraObservation``). One ``step`` is one control period (Gym's ``tau``, integrated
by explicit Euler as Gym's ``CartPoleEnv``), so a run through the env and a Drake ``Simulator``
run of the same diagram from the same start and forces give the same states.

Gym's rules, for a swing-up: the reward is Gym's ``+1`` per step with the pole within Gym's
upright band (``|theta| < 12`` degrees, wrapped) and the cart on the rail, else 0; an episode
*terminates* when the cart leaves the rail (``|x| >= 2.4`` m, Gym's bound; a Drake monitor) and
is *truncated* after ``duration`` (the experiments' 8 s). ``reset(seed)`` draws the task's
hanging start from Gym's ``np_random``. Actions are forces (N) in ``[-force_limit,
force_limit]``; a non-finite action is refused with a ``ValueError`` before it reaches the plant.

``ExpertFallback`` wraps any such env: each step it runs the project's ``UncertaintySwitch`` on
the agent's action and uncertainty (a callable of the observation) and a ``DdpMpcController``
on the true state, and applies the switch's output, so an RL or imitation baseline trained on
the env gets the same safety net as the project's learner (latched hand-over once armed and
over the threshold, or at once on a non-finite action or uncertainty).
"""

import dataclasses
import math
from collections.abc import Callable

import gymnasium
import numpy as np
from pydrake.gym import DrakeGymEnv
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator, SimulatorStatus
from pydrake.systems.framework import DiagramBuilder, EventStatus
from pydrake.systems.primitives import Saturation

from diagrams.tasks.cartpole import SUCCESS_X_LIMIT, CartPoleTask
from systems.control.mpc import DdpMpcController, MpcConfig
from systems.observation import wrap_angle
from systems.perception.camera import CameraObservationConfig
from systems.plants.cartpole import CartPoleParams
from systems.switch import SwitchConfig, UncertaintySwitch
from systems.validation import check_positive

OBSERVATIONS = ("state", "camera")
"""What the agent observes."""


@dataclasses.dataclass
class CartPoleEnvConfig:
    """Settings of ``CartPoleSwingUpEnv``.

    Attributes:
        observation: ``state`` (5 features) or ``camera`` (stacked grayscale frames).
        duration: Episode length (s) before truncation.
        period: One step (s): Gym's ``tau``.
        force_limit: The action bound (N): Gym's ``force_mag``.
        upright_degrees: Gym's upright band for the reward.
        plant: The cart-pole's parameters.
        camera: The camera observation's settings (``observation: camera``).
    """

    observation: str = "state"
    duration: float = 8.0  # the experiments' episode
    period: float = 0.02  # Gym's tau
    force_limit: float = 10.0  # Gym's force_mag
    upright_degrees: float = 12.0  # Gym's theta_threshold_radians, in degrees
    plant: CartPoleParams = dataclasses.field(default_factory=CartPoleParams)
    camera: CameraObservationConfig = dataclasses.field(default_factory=CameraObservationConfig)

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        if self.observation not in OBSERVATIONS:
            raise ValueError(
                f"CartPoleEnvConfig.observation must be one of {OBSERVATIONS}, "
                f"got {self.observation!r}"
            )
        check_positive(
            "CartPoleEnvConfig",
            duration=self.duration,
            period=self.period,
            force_limit=self.force_limit,
            upright_degrees=self.upright_degrees,
        )
        self.plant.validate()


def make_env_diagram(config: CartPoleEnvConfig, task: CartPoleTask):
    """The env's diagram: input ``action`` (force) -> ``Saturation`` -> plant; outputs
    ``observation`` and ``state``. Returns ``(diagram, plant, observation_box)``."""
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem("plant", task.make_plant())
    limit = config.force_limit
    saturation = builder.AddNamedSystem("saturation", Saturation([-limit], [limit]))
    builder.Connect(saturation.get_output_port(), task.control_input(plant))
    if config.observation == "camera":
        from diagrams.tasks.cartpole_camera import CartPoleCameraObservation

        box = CartPoleCameraObservation(config.camera, config.plant)
    else:
        box = task.make_state_observation()
    builder.AddNamedSystem("observation", box)
    state = task.state_output(plant)
    builder.Connect(state, box.GetInputPort("state"))
    builder.ExportInput(saturation.get_input_port(), "action")
    builder.ExportOutput(box.GetOutputPort("observation"), "observation")
    builder.ExportOutput(state, "state")
    diagram = builder.Build()
    diagram.set_name("cartpole_gym")
    return diagram, plant, box


class CartPoleSwingUpEnv(DrakeGymEnv):
    """The cart-pole swing-up as a Gymnasium env (see the module docstring).

    Args:
        config: The env's settings (default ``CartPoleEnvConfig()``).
    """

    metadata = {"render_modes": []}

    def __init__(self, config: CartPoleEnvConfig | None = None) -> None:
        self.config = CartPoleEnvConfig() if config is None else config
        self.config.validate()
        self.task = CartPoleTask(self.config.plant)
        diagram, self.plant, box = make_env_diagram(self.config, self.task)
        simulator = Simulator(diagram)
        ApplySimulatorConfig(self.task.simulator_config(), simulator)
        simulator.set_monitor(self._monitor)
        size = box.GetOutputPort("observation").size()
        if self.config.observation == "camera":
            observation_space = gymnasium.spaces.Box(0.0, 1.0, (size,), np.float64)
        else:
            observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (size,), np.float64)
        limit = self.config.force_limit
        super().__init__(
            simulator,
            time_step=self.config.period,
            action_space=gymnasium.spaces.Box(-limit, limit, (1,), np.float64),
            observation_space=observation_space,
            reward=self._reward,
            action_port_id="action",
            observation_port_id="observation",
            reset_handler=self._reset_state,
            render_mode=None,
        )
        self._steps = 0
        self._max_steps = int(round(self.config.duration / self.config.period))

    def state(self) -> np.ndarray:
        """The plant's current state ``[x, xdot, theta, thetadot]``."""
        context = self.plant.GetMyContextFromRoot(self.simulator.get_context())
        return self.task.state_output(self.plant).Eval(context).copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Gym's reset: a hanging start drawn from ``np_random`` (``options["state"]`` sets
        the start instead)."""
        start = None if not options else options.get("state")
        self._start = None if start is None else np.asarray(start, dtype=float)
        self._steps = 0
        return super().reset(seed=seed, options=None)

    def step(self, action):
        """Gym's step; ``truncated`` at ``duration``.

        As ``DrakeGymEnv.step``, but the simulator advances to ``steps * period`` rather
        than by ``period`` from the current time, so the integrator's steps fall on the grid
        of Drake's periodic events (the same floats as a closed-loop Simulator run) and do not
        drift by rounding.
        """
        action = np.asarray(action, dtype=float).reshape(-1)
        if action.shape != (1,) or not np.all(np.isfinite(action)):
            raise ValueError(f"CartPoleSwingUpEnv action must be one finite force, got {action}")
        context = self.simulator.get_context()
        self.action_port.FixValue(context, action)
        self._steps += 1
        try:
            status = self.simulator.AdvanceTo(self._steps * self.config.period)
        except RuntimeError as error:  # as DrakeGymEnv: the episode is cut, nothing applied
            return self.observation_port.Eval(context), 0.0, False, True, {"error": str(error)}
        observation = self.observation_port.Eval(context)
        reward = self.reward(self.simulator.get_system(), context)
        terminated = status.reason() == SimulatorStatus.ReturnReason.kReachedTerminationCondition
        truncated = not terminated and self._steps >= self._max_steps
        return observation, float(reward), bool(terminated), truncated, {}

    def _reset_state(self, simulator, context, seed) -> None:
        start = self._start if self._start is not None else self.task.draw_start(self.np_random)
        self.plant.GetMyMutableContextFromRoot(context).SetContinuousState(start)

    def _reward(self, system, context) -> float:
        x, _, theta, _ = self.state()
        upright = abs(wrap_angle(theta)) < math.radians(self.config.upright_degrees)
        return 1.0 if upright and abs(x) < SUCCESS_X_LIMIT else 0.0

    def _monitor(self, root_context):
        if self.task.termination(self.state()) is not None:
            return EventStatus.ReachedTermination(None, "the cart left the rail")
        return EventStatus.DidNothing()


class ExpertFallback(gymnasium.Wrapper):
    """The project's switch and expert in front of any ``CartPoleSwingUpEnv`` agent.

    Args:
        env: The env (a ``CartPoleSwingUpEnv``, possibly wrapped).
        uncertainty: The agent's predictive uncertainty ``[total, epistemic, aleatoric]`` (or
            one number, taken as all three) for an observation.
        switch: The switch's settings (threshold, arming time, which uncertainty).
        mpc: The expert's settings.
    """

    def __init__(
        self,
        env: gymnasium.Env,
        uncertainty: Callable[[np.ndarray], float | np.ndarray],
        switch: SwitchConfig | None = None,
        mpc: MpcConfig | None = None,
    ) -> None:
        super().__init__(env)
        base = env.unwrapped
        self.uncertainty = uncertainty
        self.switch = UncertaintySwitch(switch)
        self.expert = DdpMpcController(base.task.expert_model(), mpc)
        self._observation = None

    def reset(self, **kwargs):
        """Resets the env, the switch (learner in control) and the expert (no plan)."""
        observation, info = self.env.reset(**kwargs)
        self._switch_context = self.switch.CreateDefaultContext()
        self._expert_context = self.expert.CreateDefaultContext()
        self._observation = observation
        return observation, info | {"mode": 0.0}

    def step(self, action):
        """The switch's control for the agent's ``action``; ``info["mode"]``: 0 agent,
        1 expert (latched)."""
        base = self.env.unwrapped
        time = base.simulator.get_context().get_time()
        expert = self._tick(self.expert, self._expert_context, time, state=base.state())
        values = np.broadcast_to(np.asarray(self.uncertainty(self._observation), float), (3,))
        agent = np.asarray(action, dtype=float).reshape(-1)[:1]
        switch_context = self._switch_context
        self.switch.get_learner_control_input_port().FixValue(switch_context, agent)
        self.switch.get_expert_control_input_port().FixValue(switch_context, expert)
        self.switch.get_uncertainty_input_port().FixValue(switch_context, values)
        switch_context.SetTime(time)
        switch_context.SetDiscreteState(
            self.switch.EvalUniquePeriodicDiscreteUpdate(switch_context)
        )
        control = self.switch.GetOutputPort("control").Eval(switch_context)
        mode = float(self.switch.GetOutputPort("mode").Eval(switch_context)[0])
        observation, reward, terminated, truncated, info = self.env.step(control)
        self._observation = observation
        return observation, reward, terminated, truncated, info | {"mode": mode}

    @staticmethod
    def _tick(expert, context, time: float, state: np.ndarray) -> np.ndarray:
        """One expert tick on ``state`` at ``time``: its new control."""
        expert.get_state_input_port().FixValue(context, state)
        context.SetTime(time)
        context.SetDiscreteState(expert.EvalUniquePeriodicDiscreteUpdate(context))
        return expert.get_control_output_port().Eval(context).copy()


__all__ = ["CartPoleEnvConfig", "CartPoleSwingUpEnv", "ExpertFallback", "make_env_diagram"]
