"""The driving task: a 1/5-scale rally car laps the stadium oval at 5 m/s.

``DrivingTask`` implements ``diagrams.tasks.base.Task`` for the dynamic bicycle
(``systems.plants.bicycle``) on the oval (``systems.world.track``): an episode starts on the
centreline at a seeded arc length with its position and heading perturbed, at 5 m/s; it ends
as a failure when the car leaves the track (its centre beyond a border) or the state is not
finite; it succeeds when, at ``T``, the car is on the track. ``laps`` counts the laps a logged
run drove, and ``closest_approach`` how near it came to an obstacle, for the job's tests of
"3 laps" and "avoided". The expert is the task's MPC-DDP on either model (the true bicycle or
the learned SSGP one) with the track cost (``diagrams.tasks.driving_cost``).
"""

import dataclasses
import math
from collections.abc import Mapping, Sequence

import numpy as np
from pydrake.systems.analysis import SimulatorConfig

from diagrams.tasks.driving_cost import TrackCost, TrackCostConfig
from systems.control.mpc import DdpMpcController, MpcConfig
from systems.observation import StateFeatureObservation, angle_features
from systems.plants.bicycle import (
    PARAMETER_NAMES,
    BicycleModel,
    BicycleParams,
    BicyclePlant,
    check_bicycle_parameters,
)
from systems.plants.model import DynamicsModel
from systems.validation import check_non_negative, check_positive
from systems.world.track import OvalTrack, OvalTrackConfig

CONTROL_PERIOD = 0.02
"""The expert's period (s): 50 Hz, as AutoRally's MPC."""


def driving_mpc_config(horizon: int = 75) -> MpcConfig:
    """The expert's settings: 50 Hz, a 1.5 s horizon, both inputs boxed at 1.

    The quadratic weights of ``MpcConfig`` are unused (the track cost replaces them) and set to
    zeros of the state's size.
    """
    return MpcConfig(
        period=CONTROL_PERIOD,
        horizon=horizon,  # 1.5 s: 7.5 m of track at 5 m/s, a third of a bend
        max_iterations_per_tick=3,  # warm-started plans converge in 1-3 iterations
        cold_start_iterations=20,
        initial_guess_amplitude=0.0,  # straight ahead: nothing to break
        state_weights=[0.0] * 6,
        terminal_weights=[0.0] * 6,
        state_limits=None,
        force_limit=1.0,  # steering and throttle commands in [-1, 1]
    )


@dataclasses.dataclass
class DrivingStartConfig:
    """Where episodes start: on the centreline at a uniform arc length, perturbed.

    Attributes:
        lateral_std: Standard deviation of the lateral offset (m), clipped at ``lateral_max``.
        lateral_max: Largest lateral offset (m).
        heading_std: Standard deviation of the heading error (rad), clipped at 3 sigma.
        speed: The start speed (m/s).
    """

    lateral_std: float = 0.3
    lateral_max: float = 0.8  # half the half-width: a recoverable start
    heading_std: float = 0.1
    speed: float = 5.0

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        owner = "DrivingStartConfig"
        check_non_negative(owner, lateral_std=self.lateral_std, heading_std=self.heading_std)
        check_positive(owner, lateral_max=self.lateral_max, speed=self.speed)


class DrivingTask:
    """The rally car on the oval as a ``Task`` (see the module docstring).

    Args:
        track: The oval's dimensions.
        params: The car's nominal physical parameters.
        start: The start distribution.
        obstacles: Obstacles parked on the track, centres ``(k, 2)`` (m): in the world's
            geometry (the camera sees them); the expert is told of them in ``make_expert``.
    """

    name = "driving"
    num_states = 6
    num_controls = 2
    parameter_names = PARAMETER_NAMES
    demonstration_noise_scale = (0.05, 0.0)  # steering only (commands in [-1, 1]); throttle clean

    def __init__(
        self,
        track: OvalTrackConfig | None = None,
        params: BicycleParams | None = None,
        start: DrivingStartConfig | None = None,
        obstacles: Sequence[Sequence[float]] = (),
    ) -> None:
        self.track = OvalTrack(track)
        self.obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 2)
        if not np.all(np.isfinite(self.obstacles)):
            raise ValueError("DrivingTask.obstacles must be finite (k, 2) positions")
        self.params = BicycleParams() if params is None else dataclasses.replace(params)
        self.params.validate()
        self.start = DrivingStartConfig() if start is None else start
        self.start.validate()

    def make_plant(self) -> BicyclePlant:
        """A ``BicyclePlant`` with ``params``."""
        return BicyclePlant(self.params)

    def state_output(self, plant):
        """The plant's ``state`` port."""
        return plant.get_state_output_port()

    def control_input(self, plant):
        """The plant's ``control`` port ``[steering, throttle]``."""
        return plant.get_control_input_port()

    def set_plant_parameters(self, plant, context, values: Mapping[str, float]) -> None:
        """Sets named ``BicycleParams`` entries (e.g. ``friction``) in ``context``."""
        check_bicycle_parameters("driving", values)
        plant.set_parameters(context, **values)

    def add_geometry(self, builder, state, scene) -> None:
        """The oval, its obstacles and the car (``systems.world.track_scene``)."""
        from systems.world.track_scene import add_track_scene

        add_track_scene(builder, state, scene, self.track, self.obstacles)

    def expert_model(self) -> BicycleModel:
        """The true bicycle with the nominal parameters (the learned model is the job's)."""
        return BicycleModel(self.params)

    def make_expert(
        self,
        model: DynamicsModel | None = None,
        obstacles: Sequence[Sequence[float]] = (),
        cost: TrackCostConfig | None = None,
        config: MpcConfig | None = None,
        told_obstacles: int = 0,
    ) -> DdpMpcController:
        """The MPC-DDP expert on ``model`` (default ``expert_model()``) with the track cost:
        ``obstacles`` known from the start, and ``told_obstacles`` it learns of while it drives
        (its ``cost_parameters`` input, ``TrackObstacle``'s ``obstacle`` output)."""
        model = self.expert_model() if model is None else model
        config = driving_mpc_config() if config is None else config
        track_cost = TrackCost(self.track, cost, obstacles, config.period, told_obstacles)
        return DdpMpcController(model, config, cost=track_cost)

    def simulator_config(self) -> SimulatorConfig:
        """Second-order Runge-Kutta at 5 ms, fixed steps (a quarter of the control period)."""
        return SimulatorConfig(
            integration_scheme="runge_kutta2",
            max_step_size=0.005,
            accuracy=1e-4,
            use_error_control=False,
        )

    def make_state_observation(self) -> StateFeatureObservation:
        """``[x, y, sin yaw, cos yaw, vx, vy, yaw_rate]``."""
        return StateFeatureObservation(6, (2,))

    def observe(self, states: np.ndarray) -> np.ndarray:
        """``[x, y, sin yaw, cos yaw, vx, vy, yaw_rate]`` of each state."""
        return angle_features(states, (2,))

    def draw_demonstration_start(self, rng: np.random.Generator) -> np.ndarray:
        """The evaluation's starts (``draw_start``): the offsets and heading errors already
        show the expert's recoveries."""
        return self.draw_start(rng)

    def settings(self) -> dict[str, object]:
        """The track, the car, the starts and the obstacles."""
        return {
            "track": self.track.config,
            "params": self.params,
            "start": self.start,
            "obstacles": self.obstacles.tolist(),
        }

    def draw_start(self, rng: np.random.Generator) -> np.ndarray:
        """On the centreline at a uniform arc length, offset and turned (``start``)."""
        start = self.start
        s = rng.uniform(0.0, self.track.length)
        offset = float(
            np.clip(rng.normal(0.0, start.lateral_std), -start.lateral_max, start.lateral_max)
        )
        heading_error = float(
            np.clip(
                rng.normal(0.0, start.heading_std), -3 * start.heading_std, 3 * start.heading_std
            )
        )
        x, y, heading = self.track.centreline(s, offset)
        return np.array([float(x), float(y), float(heading) + heading_error, start.speed, 0.0, 0.0])

    def is_success(self, state: np.ndarray) -> bool:
        """Finite and on the track."""
        state = np.asarray(state, dtype=float)
        return bool(np.all(np.isfinite(state)) and self.track.is_on_track(state[0], state[1]))

    def termination(self, state: np.ndarray) -> str | None:
        """Leaving the track (or a non-finite state) ends an episode."""
        state = np.asarray(state, dtype=float)
        if not np.all(np.isfinite(state)):
            return "the car's state is not finite"
        if not self.track.is_on_track(state[0], state[1]):
            return "the car left the track"
        return None

    def laps(self, states: np.ndarray) -> float:
        """Laps driven along a logged run ``(T, 6)`` (counter-clockwise, unwrapped)."""
        s = self.track.arc_length(states[:, 0], states[:, 1])
        steps = np.diff(s)
        length = self.track.length
        steps = np.where(steps < -length / 2, steps + length, steps)
        steps = np.where(steps > length / 2, steps - length, steps)
        return float(np.sum(steps) / length)

    @staticmethod
    def closest_approach(states: np.ndarray, obstacles: Sequence[Sequence[float]]) -> float:
        """The smallest distance (m) from the car's centre to any obstacle's centre."""
        obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 2)
        if len(obstacles) == 0:
            return math.inf
        gaps = states[:, None, :2] - obstacles[None, :, :]
        return float(np.min(np.linalg.norm(gaps, axis=-1)))


__all__ = ["CONTROL_PERIOD", "DrivingStartConfig", "DrivingTask", "driving_mpc_config"]
