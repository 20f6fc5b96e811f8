"""The pendulum swing-up task: Drake's ``PendulumPlant``, hanging starts, held upright at ``T``.

``PendulumTask`` implements ``diagrams.tasks.base.Task`` for ``pydrake.examples.PendulumPlant``
(state ``[theta, thetadot]``, ``theta = 0`` hanging down, input ``tau``): the episode starts at
rest near the hanging state and succeeds when, at ``T``, the wrapped ``|theta - pi|`` is below
15 degrees and ``|thetadot|`` below 1 rad/s (held upright, not swinging through). The learner
sees ``[sin theta, cos theta, thetadot]``.

Torque limit. ``TORQUE_LIMIT`` (2 N m) is well below the ``m g l = 4.9`` N m it takes to hold
the pendulum horizontal, so a swing-up has to pump energy over several swings. Drake's plant
does not saturate its input; the limit is enforced by every controller that drives it in the
project's loops: the expert's box constraint (``pendulum_mpc_config().force_limit``), the
policy's clip (``PolicyConfig.force_limit``) and the switch's clip
(``pendulum_switch_config().force_limit``). A controller wired to the plant by other means
(e.g. an actuator noise box) is not bounded by the plant.

Nominal parameters. ``PendulumPlant`` takes no parameters at construction, so a fresh plant's
context holds ``PendulumParams()``'s defaults (1 kg, 0.5 m, 0.1 kg m^2/s, 9.81 m/s^2); they are
the task's nominal values, and a disturbance changes them through ``set_plant_parameters``.
"""

import math
from collections.abc import Mapping

import numpy as np
from pydrake.examples import PendulumGeometry, PendulumPlant
from pydrake.systems.analysis import SimulatorConfig

from systems.control.mpc import DdpMpcController, MpcConfig
from systems.observation import StateFeatureObservation, angle_features, wrap_angle
from systems.plants.pendulum import PARAMETER_NAMES, PendulumModel, check_pendulum_parameters
from systems.switch import SwitchConfig

TORQUE_LIMIT = 2.0
"""Largest torque magnitude (N m) any controller applies: about 40% of ``m g l``."""

SUCCESS_ANGLE_LIMIT = math.radians(15.0)
"""Success bound on the wrapped ``|theta - pi|`` at ``T`` (the cart-pole's 15 degrees)."""

SUCCESS_RATE_LIMIT = 1.0
"""Success bound on ``|thetadot|`` at ``T`` (rad/s): held upright, not swinging through."""

ANGLE_INDICES = (0,)
"""``theta`` is the pendulum's one angle."""

UPRIGHT = (math.pi, 0.0)
"""The target state ``[theta, thetadot]``: upright, at rest."""


def is_success(state: np.ndarray) -> bool:
    """Finite, wrapped ``|theta - pi| < 15 deg`` and ``|thetadot| < 1 rad/s``."""
    state = np.asarray(state, dtype=float)
    return bool(
        np.all(np.isfinite(state))
        and abs(wrap_angle(state[0] - math.pi)) < SUCCESS_ANGLE_LIMIT
        and abs(state[1]) < SUCCESS_RATE_LIMIT
    )


def pendulum_mpc_config(torque_limit: float = TORQUE_LIMIT) -> MpcConfig:
    """The expert's settings for the pendulum at 50 Hz.

    Args:
        torque_limit: The box on the planned torque (N m).
    """
    return MpcConfig(
        period=0.02,  # 50 Hz, as the cart-pole's expert
        # 2.5 s, nearly two natural periods (1.4 s): a 1.5 kg pendulum needs one more pump than
        # 1.5 or 2 s look ahead (measured from hanging: 16/16 up by 3.4 s; 15/16 with 75 or 100)
        horizon=125,
        cold_start_iterations=30,
        initial_guess_amplitude=torque_limit,  # a full-torque pump breaks the symmetry
        initial_guess_cycles=1.0,  # one slow pump over the horizon (2 cycles: no better)
        state_weights=[1.0, 0.01],  # [theta, thetadot]: mostly the angle
        control_weight=0.01,  # torque is cheap: the box bounds it
        terminal_weights=[100.0, 1.0],  # end upright and at rest
        force_limit=torque_limit,
        target_state=list(UPRIGHT),
        state_limits=None,  # nothing to keep off
    )


def pendulum_switch_config(torque_limit: float = TORQUE_LIMIT) -> SwitchConfig:
    """The switch's settings: it clips the applied torque at ``torque_limit`` (N m).

    Args:
        torque_limit: The bound on the switch's output.
    """
    return SwitchConfig(force_limit=torque_limit)


class PendulumTask:
    """The pendulum swing-up as a ``Task``, on Drake's ``PendulumPlant``.

    Args:
        torque_limit: The torque bound (N m) of ``pendulum_mpc_config`` and
            ``pendulum_switch_config`` for this task; the plant itself does not saturate.
    """

    name = "pendulum"
    num_states = 2
    num_controls = 1
    parameter_names = PARAMETER_NAMES
    demonstration_noise_scale = (0.1,)  # N m per unit: a noise_std_max of 3 is 15% of 2 N m

    def __init__(self, torque_limit: float = TORQUE_LIMIT) -> None:
        if not (math.isfinite(torque_limit) and torque_limit > 0):
            raise ValueError(f"torque_limit must be finite and > 0, got {torque_limit!r}")
        self.torque_limit = float(torque_limit)

    def make_plant(self) -> PendulumPlant:
        """A ``PendulumPlant`` (``PendulumParams()`` in its default context)."""
        return PendulumPlant()

    def state_output(self, plant):
        """The plant's ``state`` port ``[theta, thetadot]``."""
        return plant.get_state_output_port()

    def control_input(self, plant):
        """The plant's ``tau`` (torque) port."""
        return plant.get_input_port()

    def set_plant_parameters(self, plant, context, values: Mapping[str, float]) -> None:
        """Sets named ``PendulumParams`` entries (e.g. ``mass``) in the plant's ``context``.

        Raises:
            ValueError: an unknown name or an out-of-range value
                (``check_pendulum_parameters``).
        """
        check_pendulum_parameters("pendulum", values)
        parameters = plant.get_mutable_parameters(context)
        for name, value in values.items():
            parameters.SetAtIndex(PARAMETER_NAMES.index(name), float(value))

    def add_geometry(self, builder, state, scene) -> None:
        """Drake's ``PendulumGeometry``."""
        PendulumGeometry.AddToBuilder(builder, state, scene)

    def expert_model(self) -> PendulumModel:
        """``PendulumModel`` with the nominal ``PendulumParams()``."""
        return PendulumModel()

    def make_expert(self, config: MpcConfig | None = None) -> DdpMpcController:
        """The MPC-DDP expert on ``expert_model()`` (default ``pendulum_mpc_config`` at this
        task's torque limit)."""
        config = pendulum_mpc_config(self.torque_limit) if config is None else config
        return DdpMpcController(self.expert_model(), config)

    def observe(self, states: np.ndarray) -> np.ndarray:
        """``[sin theta, cos theta, thetadot]`` of each state."""
        return angle_features(states, ANGLE_INDICES)

    def draw_demonstration_start(self, rng: np.random.Generator) -> np.ndarray:
        """Half the episodes from the task's starts, half anywhere (uniform angle, ``|thetadot|``
        up to 4 rad/s: the recoveries)."""
        if rng.uniform() < 0.5:
            return self.draw_start(rng)
        return np.array([rng.uniform(-math.pi, math.pi), rng.uniform(-4.0, 4.0)])

    def settings(self) -> dict[str, object]:
        """The torque limit."""
        return {"torque_limit": self.torque_limit}

    def simulator_config(self) -> SimulatorConfig:
        """Explicit Euler at the 50 Hz control period (the step the expert's model takes)."""
        return SimulatorConfig(
            integration_scheme="explicit_euler",
            max_step_size=0.02,
            accuracy=1e-6,
            use_error_control=False,
        )

    def make_state_observation(self) -> StateFeatureObservation:
        """``[sin theta, cos theta, thetadot]``."""
        return StateFeatureObservation(2, ANGLE_INDICES)

    def draw_start(self, rng: np.random.Generator) -> np.ndarray:
        """At rest, ``theta`` uniform in ``+-0.1`` rad about hanging."""
        return np.array([rng.uniform(-0.1, 0.1), 0.0])

    def is_success(self, state: np.ndarray) -> bool:
        """``is_success``."""
        return is_success(state)

    def termination(self, state: np.ndarray) -> str | None:
        """Only a non-finite state ends an episode early (the pendulum has no bounds)."""
        if not np.all(np.isfinite(state)):
            return "the pendulum's state is not finite"
        return None


__all__ = [
    "ANGLE_INDICES",
    "PendulumTask",
    "SUCCESS_ANGLE_LIMIT",
    "SUCCESS_RATE_LIMIT",
    "TORQUE_LIMIT",
    "UPRIGHT",
    "is_success",
    "pendulum_mpc_config",
    "pendulum_switch_config",
    "wrap_angle",
]
