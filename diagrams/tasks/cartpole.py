"""The cart-pole swing-up task: Gym's cart-pole, hanging starts, the paper's success test.

``CartPoleTask`` implements ``diagrams.tasks.base.Task`` for ``CartPolePlant``: the episode
starts at rest near the hanging state, succeeds when ``|x_T| < 2.4`` m and the wrapped
``|theta_T| < 15`` degrees, and ends early, as a failure, once the cart leaves the rail
(``|x| >= 2.4``, Gym's termination). The learner sees ``[x, xdot, sin theta, cos theta,
thetadot]`` (``state_to_observation``) or, in the camera job, rendered frames
(``diagrams.tasks.cartpole_camera``).
"""

import dataclasses
import math
from collections.abc import Mapping

import numpy as np
from pydrake.systems.analysis import SimulatorConfig

from systems.control.mpc import DdpMpcController, MpcConfig
from systems.forecast import StateLimit
from systems.learning.identification import IdentificationConfig, OnlineParameterIdentifier
from systems.observation import StateFeatureObservation, angle_features, wrap_angle
from systems.plants.cartpole import (
    PARAMETER_NAMES,
    CartPoleGeometry,
    CartPoleModel,
    CartPoleParams,
    CartPolePlant,
)
from systems.plants.cartpole_regressor import CartPoleRegressor
from systems.validation import check_between, check_non_negative

SUCCESS_X_LIMIT = 2.4
"""The paper's (and Gym's) success bound on ``|x_T|`` in m."""

SUCCESS_THETA_LIMIT = math.radians(15.0)
"""The paper's success bound on ``|theta_T|`` (15 degrees), on the wrapped angle."""

ANGLE_INDICES = (2,)
"""``theta`` is the cart-pole's one angle."""


def is_success(state: np.ndarray) -> bool:
    """The paper's terminal test: ``|x| < 2.4`` and ``|theta| < 15 deg`` (wrapped), all finite."""
    state = np.asarray(state, dtype=float)
    return bool(
        np.all(np.isfinite(state))
        and abs(state[0]) < SUCCESS_X_LIMIT
        and abs(wrap_angle(state[2])) < SUCCESS_THETA_LIMIT
    )


def gym_simulator_config() -> SimulatorConfig:
    """Gym's own integration: ``CartPoleEnv.step`` is one explicit Euler step of
    ``tau = 0.02`` s, so the plant is integrated by explicit Euler at the control period."""
    return SimulatorConfig(
        integration_scheme="explicit_euler",  # Gym's x += tau * f(x, u)
        max_step_size=0.02,  # Gym's tau, equal to the control period
        accuracy=1e-6,  # read only by error-controlled schemes
        use_error_control=False,  # fixed steps, as Gym
    )


def draw_hanging_start(
    rng: np.random.Generator, x_range: float = 0.2, theta_range: float = 0.1
) -> np.ndarray:
    """The task's start: at rest, ``x`` in ``+-x_range``, ``theta`` in ``pi +- theta_range``."""
    return np.array(
        [rng.uniform(-x_range, x_range), 0.0, math.pi + rng.uniform(-theta_range, theta_range), 0.0]
    )


@dataclasses.dataclass
class CartPoleDemonstrationStarts:
    """Where the cart-pole's demonstration episodes start: near the hanging state (the task's
    own starts) or anywhere (uniform angle and velocities: the recoveries a learner may need).

    Attributes:
        hanging_fraction: Share of episodes starting near the hanging state.
        hanging_x_range: ``|x0|`` bound (m) of hanging starts.
        hanging_theta_range: ``|theta0 - pi|`` bound (rad) of hanging starts.
        random_x_range: ``|x0|`` bound of the other starts.
        random_xdot_range: ``|xdot0|`` bound of the other starts.
        random_thetadot_range: ``|thetadot0|`` bound of the other starts (any angle).
    """

    hanging_fraction: float = 0.6  # most data on the task's own start distribution
    hanging_x_range: float = 0.2  # the task's start spread
    hanging_theta_range: float = 0.1  # the task's start spread
    random_x_range: float = 1.0  # recoveries away from the centre
    random_xdot_range: float = 1.0
    random_thetadot_range: float = 8.0  # a spinning pole: the learner's typical failure

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        owner = "CartPoleDemonstrationStarts"
        check_between(owner, 0.0, 1.0, hanging_fraction=self.hanging_fraction)
        check_non_negative(
            owner,
            hanging_x_range=self.hanging_x_range,
            hanging_theta_range=self.hanging_theta_range,
            random_x_range=self.random_x_range,
            random_xdot_range=self.random_xdot_range,
            random_thetadot_range=self.random_thetadot_range,
        )

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        """One initial state ``[x, xdot, theta, thetadot]``."""
        if rng.uniform() < self.hanging_fraction:
            return np.array(
                [
                    rng.uniform(-self.hanging_x_range, self.hanging_x_range),
                    0.0,
                    math.pi + rng.uniform(-self.hanging_theta_range, self.hanging_theta_range),
                    0.0,
                ]
            )
        return np.array(
            [
                rng.uniform(-self.random_x_range, self.random_x_range),
                rng.uniform(-self.random_xdot_range, self.random_xdot_range),
                rng.uniform(-math.pi, math.pi),
                rng.uniform(-self.random_thetadot_range, self.random_thetadot_range),
            ]
        )


def state_to_observation(states: np.ndarray) -> np.ndarray:
    """``[x, xdot, theta, thetadot]`` rows to ``[x, xdot, sin theta, cos theta, thetadot]``."""
    return angle_features(states, ANGLE_INDICES)


class CartPoleTask:
    """The cart-pole swing-up as a ``Task``.

    Args:
        params: The true plant's nominal parameters (default Gym's); the expert's model starts
            from the same values.
        demonstration_starts: Where demonstration episodes start (default
            ``CartPoleDemonstrationStarts()``).
    """

    name = "cartpole"
    num_states = 4
    num_controls = 1
    parameter_names = PARAMETER_NAMES
    demonstration_noise_scale = (1.0,)  # noise in newtons

    def __init__(
        self,
        params: CartPoleParams | None = None,
        demonstration_starts: CartPoleDemonstrationStarts | None = None,
    ) -> None:
        self.params = CartPoleParams() if params is None else params
        self.params.validate()
        starts = demonstration_starts
        self.demonstration_starts = CartPoleDemonstrationStarts() if starts is None else starts
        self.demonstration_starts.validate()

    def make_plant(self) -> CartPolePlant:
        """A ``CartPolePlant`` with ``params``."""
        return CartPolePlant(self.params)

    def state_output(self, plant):
        """The plant's ``state`` port."""
        return plant.get_state_output_port()

    def control_input(self, plant):
        """The plant's ``control`` (force) port."""
        return plant.get_control_input_port()

    def set_plant_parameters(self, plant, context, values: Mapping[str, float]) -> None:
        """``CartPolePlant.set_parameters`` (e.g. ``cart_mass``)."""
        plant.set_parameters(context, **values)

    def add_geometry(self, builder, state, scene) -> None:
        """The cart, pole and rail (``CartPoleGeometry``)."""
        CartPoleGeometry.AddToBuilder(builder, state, scene, self.params)

    def expert_model(self) -> CartPoleModel:
        """Gym's equations with ``params``."""
        return CartPoleModel(self.params)

    def forecast_limits(self) -> tuple[list[StateLimit], list[StateLimit]]:
        """``(path, terminal)`` limits of a forecast (``systems.forecast``): on the path, the
        point the cart could stop at stays on the rail, braking with the full force on the
        nominal cart and pole (a lighter cart stops sooner); at the episode's end, the success
        test."""
        braking = self.params.force_limit / (self.params.cart_mass + self.params.pole_mass)
        path = [StateLimit(0, SUCCESS_X_LIMIT, velocity_index=1, deceleration=braking)]
        terminal = [
            StateLimit(0, SUCCESS_X_LIMIT),
            StateLimit(2, SUCCESS_THETA_LIMIT, angle=True),
        ]
        return path, terminal

    def make_expert(self, config: MpcConfig | None = None) -> DdpMpcController:
        """The MPC-DDP expert on ``expert_model()`` (default ``MpcConfig()``)."""
        return DdpMpcController(self.expert_model(), MpcConfig() if config is None else config)

    def make_identifier(
        self, config: IdentificationConfig | None = None, period: float = 0.02
    ) -> OnlineParameterIdentifier:
        """Online identification of the four parameters from the manipulator-equation
        regressor (``CartPoleRegressor``), starting from ``params``, at ``period``."""
        return OnlineParameterIdentifier(
            CartPoleRegressor(),
            self.params.as_vector(),
            self.num_states,
            self.num_controls,
            period,
            self.params.force_limit,
            config,
            angle_indices=CartPoleModel.angle_indices,
        )

    def observe(self, states: np.ndarray) -> np.ndarray:
        """``state_to_observation``."""
        return state_to_observation(states)

    def draw_demonstration_start(self, rng: np.random.Generator) -> np.ndarray:
        """``demonstration_starts.draw``."""
        return self.demonstration_starts.draw(rng)

    def settings(self) -> dict[str, object]:
        """The plant's parameters and the demonstration starts."""
        return {"params": self.params, "demonstration_starts": self.demonstration_starts}

    def simulator_config(self) -> SimulatorConfig:
        """``gym_simulator_config``."""
        return gym_simulator_config()

    def make_state_observation(self) -> StateFeatureObservation:
        """``[x, xdot, sin theta, cos theta, thetadot]``."""
        return StateFeatureObservation(4, ANGLE_INDICES)

    def draw_start(self, rng: np.random.Generator) -> np.ndarray:
        """``draw_hanging_start``."""
        return draw_hanging_start(rng)

    def is_success(self, state: np.ndarray) -> bool:
        """``is_success``."""
        return is_success(state)

    def termination(self, state: np.ndarray) -> str | None:
        """The cart left the rail (``|x| >= 2.4``, or a non-finite position)."""
        if not abs(state[0]) < SUCCESS_X_LIMIT:  # also catches nan
            return "the cart left the rail"
        return None
