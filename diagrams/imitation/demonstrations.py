"""Expert demonstrations: the MPC-DDP expert run under a Simulator from randomised starts.

Each episode starts either hanging (``theta = pi`` plus noise, the task's start) or anywhere
(uniform angle and velocities: the recoveries a learner may need). During an episode the
executed force is perturbed by DART noise (``systems.control.dart_noise.DartNoise``) while the label
is the expert's own command, so the data shows how the expert recovers from the states a
slightly wrong learner visits.

A sample pairs the observation at ``t_k`` (``[x, xdot, sin theta, cos theta, thetadot]``) with
the expert's command computed from ``x(t_k)``. Saved as ``.npz`` with the config (YAML) and seed.
"""

import dataclasses
import functools
import io
import math
from pathlib import Path

import numpy as np
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.systems.analysis import SimulatorConfig

from diagrams.builders import MakeClosedLoopDiagram
from diagrams.runtime.backends import check_workers, run_ordered
from diagrams.runtime.outputs import atomic_path
from diagrams.tasks.cartpole import CartPoleTask, gym_simulator_config, state_to_observation
from systems.atomic import reading
from systems.control.dart_noise import DartNoise
from systems.control.mpc import DdpMpcController, MpcConfig
from systems.plants.cartpole import CartPoleParams
from systems.validation import check_between, check_count, check_non_negative, check_positive


@dataclasses.dataclass
class DemonstrationConfig:
    """How the demonstrations are collected.

    Attributes:
        episodes: Number of expert episodes.
        duration: Seconds per episode.
        hanging_fraction: Share of episodes starting near the hanging state.
        hanging_x_range: ``|x0|`` bound (m) of hanging starts.
        hanging_theta_range: ``|theta0 - pi|`` bound (rad) of hanging starts.
        random_x_range: ``|x0|`` bound of the other starts.
        random_xdot_range: ``|xdot0|`` bound of the other starts.
        random_thetadot_range: ``|thetadot0|`` bound of the other starts (any angle).
        noise_std_max: DART noise std (N) per episode is uniform in ``[0, noise_std_max]``.
        seed: Seed of every draw.

    The expert, the plant and the integrator are the job's own (``DemonstrationSetup``).
    """

    episodes: int = 150  # 60k samples: 100/100 learner swing-ups (100 episodes gave 89/100)
    duration: float = 8.0  # the task's episode length: swing-up plus holding
    hanging_fraction: float = 0.6  # most data on the task's own start distribution
    hanging_x_range: float = 0.2  # the task's start spread
    hanging_theta_range: float = 0.1  # the task's start spread
    random_x_range: float = 1.0  # recoveries away from the centre
    random_xdot_range: float = 1.0
    random_thetadot_range: float = 8.0  # a spinning pole: the learner's typical failure
    noise_std_max: float = 3.0  # up to 30% of the force limit: visible recoveries
    seed: int = 0

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        owner = "DemonstrationConfig"
        check_count(owner, episodes=self.episodes)
        check_positive(owner, duration=self.duration)
        check_between(owner, 0.0, 1.0, hanging_fraction=self.hanging_fraction)
        check_non_negative(
            owner,
            hanging_x_range=self.hanging_x_range,
            hanging_theta_range=self.hanging_theta_range,
            random_x_range=self.random_x_range,
            random_xdot_range=self.random_xdot_range,
            random_thetadot_range=self.random_thetadot_range,
            noise_std_max=self.noise_std_max,
        )


@dataclasses.dataclass
class DemonstrationSetup:
    """Everything that makes a set of demonstrations: how they are drawn, and the closed loop
    (plant, expert, integrator) that runs them. Stored with the data as YAML.

    Attributes:
        demonstrations: Episodes, starts, noise, seed.
        plant: The true plant's parameters.
        mpc: The expert.
        simulator: Drake's integrator settings.
    """

    demonstrations: DemonstrationConfig = dataclasses.field(default_factory=DemonstrationConfig)
    plant: CartPoleParams = dataclasses.field(default_factory=CartPoleParams)
    mpc: MpcConfig = dataclasses.field(default_factory=MpcConfig)
    simulator: SimulatorConfig = dataclasses.field(default_factory=gym_simulator_config)


@dataclasses.dataclass
class Demonstrations:
    """Observation / expert-label pairs.

    Attributes:
        observations: ``(S, 5)``.
        controls: Expert commands ``(S, 1)`` (the labels).
        states: Full states ``(S, 4)``.
        times: Time of each sample within its episode ``(S,)``.
        episodes: Episode index of each sample ``(S,)``.
        config_yaml: The ``DemonstrationSetup`` that made them (YAML).
    """

    observations: np.ndarray
    controls: np.ndarray
    states: np.ndarray
    times: np.ndarray
    episodes: np.ndarray
    config_yaml: str

    def __len__(self) -> int:
        return int(self.observations.shape[0])

    def select(self, episode_mask: np.ndarray) -> "Demonstrations":
        """The samples of the episodes where ``episode_mask[episode]`` is true."""
        keep = np.asarray(episode_mask)[self.episodes]
        return Demonstrations(
            self.observations[keep],
            self.controls[keep],
            self.states[keep],
            self.times[keep],
            self.episodes[keep],
            self.config_yaml,
        )


def draw_start(config: DemonstrationConfig, rng: np.random.Generator) -> np.ndarray:
    """One initial state from the config's start distribution."""
    if rng.uniform() < config.hanging_fraction:
        return np.array(
            [
                rng.uniform(-config.hanging_x_range, config.hanging_x_range),
                0.0,
                math.pi + rng.uniform(-config.hanging_theta_range, config.hanging_theta_range),
                0.0,
            ]
        )
    return np.array(
        [
            rng.uniform(-config.random_x_range, config.random_x_range),
            rng.uniform(-config.random_xdot_range, config.random_xdot_range),
            rng.uniform(-math.pi, math.pi),
            rng.uniform(-config.random_thetadot_range, config.random_thetadot_range),
        ]
    )


class _EpisodeRunner:
    """Runs demonstration episodes on one expert diagram (one per process)."""

    def __init__(self, setup_yaml: str) -> None:
        setup = demonstration_config_from_yaml(setup_yaml)
        self.setup = setup
        self.noise = DartNoise(setup.mpc.period, 0.0, setup.mpc.force_limit)
        task = CartPoleTask(setup.plant)
        expert = DdpMpcController(task.expert_model(), setup.mpc)
        self.loop = MakeClosedLoopDiagram(task, expert, setup.mpc.period, actuator=self.noise)

    def __call__(self, episode: tuple[int, np.ndarray, float, int]) -> dict[str, np.ndarray]:
        index, start, noise_std, noise_seed = episode
        setup, loop, noise = self.setup, self.loop, self.noise
        simulator = loop.create_simulator(start, None, setup.simulator, initialize=False)
        context = simulator.get_mutable_context()
        noise.set_noise(noise.GetMyMutableContextFromRoot(context), noise_std, noise_seed)
        simulator.Initialize()
        simulator.AdvanceTo(setup.demonstrations.duration)
        logs = loop.logs(simulator.get_context())
        count = logs["control"].size
        states = logs["state"][:count]
        return {
            "observations": state_to_observation(states),
            "controls": logs["control"][:, None],
            "states": states,
            "times": logs["time"][:count],
            "episodes": np.full(count, index),
        }


def collect_demonstrations(
    config: DemonstrationConfig,
    progress: bool = True,
    workers: int = 1,
    plant: CartPoleParams | None = None,
    mpc: MpcConfig | None = None,
    simulator: SimulatorConfig | None = None,
) -> Demonstrations:
    """Runs the expert episodes and returns their samples.

    Every episode's start and noise are drawn up front from ``config.seed``, so the data are
    identical for any number of ``workers`` (processes, each with its own diagram).

    Args:
        config: How the episodes are drawn.
        progress: Show a progress bar.
        workers: Workers (processes, or Ray actors with ``--backend ray``).
        plant, mpc, simulator: The closed loop (defaults: Gym's cart-pole, the default expert,
            Gym's explicit Euler).
    """
    config.validate()
    check_workers(workers)
    setup = DemonstrationSetup(
        config,
        CartPoleParams() if plant is None else plant,
        MpcConfig() if mpc is None else mpc,
        gym_simulator_config() if simulator is None else simulator,
    )
    rng = np.random.default_rng(config.seed)
    episodes = []
    for index in range(config.episodes):
        start = draw_start(config, rng)
        noise_std = float(rng.uniform(0.0, config.noise_std_max))
        episodes.append((index, start, noise_std, int(rng.integers(2**31))))
    config_yaml = yaml_dump_typed(setup)
    make_runner = functools.partial(_EpisodeRunner, config_yaml)
    description = "demonstrations" if progress else None
    results = run_ordered(make_runner, episodes, workers, description)
    arrays = {key: np.concatenate([r[key] for r in results]) for key in results[0]}
    return Demonstrations(config_yaml=config_yaml, **arrays)


def save_demonstrations(path: str | Path, demonstrations: Demonstrations) -> Path:
    """Writes ``.npz`` (arrays + config YAML) atomically."""
    buffer = io.BytesIO()
    np.savez_compressed(
        buffer,
        observations=demonstrations.observations,
        controls=demonstrations.controls,
        states=demonstrations.states,
        times=demonstrations.times,
        episodes=demonstrations.episodes,
        config_yaml=np.array(demonstrations.config_yaml),
    )
    with atomic_path(path) as temporary:
        temporary.write_bytes(buffer.getvalue())
    return Path(path)


def load_demonstrations(path: str | Path) -> Demonstrations:
    """Reads what ``save_demonstrations`` wrote; raises ValueError naming a missing array."""
    with reading(path, "demonstrations file (.npz)"), np.load(path, allow_pickle=False) as data:
        missing = {
            "observations",
            "controls",
            "states",
            "times",
            "episodes",
            "config_yaml",
        } - set(data.files)
        if missing:
            raise ValueError(f"{path}: not a demonstrations file, missing {sorted(missing)}")
        return Demonstrations(
            observations=data["observations"],
            controls=data["controls"],
            states=data["states"],
            times=data["times"],
            episodes=data["episodes"],
            config_yaml=str(data["config_yaml"]),
        )


def demonstration_config_from_yaml(text: str) -> DemonstrationSetup:
    """Parses the YAML stored with demonstrations."""
    return yaml_load_typed(schema=DemonstrationSetup, data=text)
