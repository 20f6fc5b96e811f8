"""Expert demonstrations for any task: the MPC-DDP expert run under a Simulator from the task's
demonstration starts.

The task supplies what is its own (``diagrams.tasks.base.Task``): the start distribution of
demonstration episodes (``draw_demonstration_start``: wider than the evaluation's, so the data
hold the recoveries a learner may need), the learner's observation of a state (``observe``),
the expert (``make_expert``) and the scale of the demonstration noise per control
(``demonstration_noise_scale``). During an episode the executed control is perturbed by DART
noise (``systems.control.dart_noise.DartNoise``) while the label is the expert's own command,
so the data show how the expert recovers from the states a slightly wrong learner visits.

A sample pairs the observation at ``t_k`` with the expert's command computed from ``x(t_k)``.
Saved as ``.npz`` with the setup (YAML) that made them.
"""

import dataclasses
import functools
import io
from pathlib import Path

import numpy as np
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.systems.analysis import SimulatorConfig

from diagrams.builders import MakeClosedLoopDiagram
from diagrams.runtime.backends import check_workers, run_ordered
from diagrams.runtime.cache import canonical
from diagrams.runtime.outputs import atomic_path
from diagrams.tasks.base import Task
from systems.atomic import reading
from systems.control.dart_noise import DartNoise
from systems.control.mpc import MpcConfig
from systems.validation import check_count, check_non_negative, check_positive


@dataclasses.dataclass
class DemonstrationConfig:
    """How many demonstrations, how long, how noisy.

    Attributes:
        episodes: Number of expert episodes.
        duration: Seconds per episode.
        noise_std_max: Each episode's DART noise std is uniform in ``[0, noise_std_max]``
            times the task's ``demonstration_noise_scale`` (per control, in its units).
        seed: Seed of every draw (starts, noise levels, noise streams).

    The starts, the observation and the noise's units are the task's; the expert, the plant
    and the integrator are the job's.
    """

    episodes: int = 150  # 60k cart-pole samples: 100/100 learner swing-ups (100 gave 89/100)
    duration: float = 8.0  # the cart-pole's episode length: swing-up plus holding
    noise_std_max: float = 3.0  # the cart-pole: up to 3 N, 30% of the force limit
    seed: int = 0

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        owner = "DemonstrationConfig"
        check_count(owner, episodes=self.episodes)
        check_positive(owner, duration=self.duration)
        check_non_negative(owner, noise_std_max=self.noise_std_max)


@dataclasses.dataclass
class DemonstrationSetup:
    """Everything that makes a set of demonstrations, stored with the data as YAML.

    Attributes:
        demonstrations: Episodes, noise, seed.
        task: The task's own settings (``Task.settings``), canonical text.
        mpc: The expert.
        simulator: Drake's integrator settings.
    """

    demonstrations: DemonstrationConfig = dataclasses.field(default_factory=DemonstrationConfig)
    task: str = ""
    mpc: MpcConfig = dataclasses.field(default_factory=MpcConfig)
    simulator: SimulatorConfig = dataclasses.field(default_factory=SimulatorConfig)


@dataclasses.dataclass
class Demonstrations:
    """Observation / expert-label pairs.

    Attributes:
        observations: ``(S, o)``: the task's observation of each state.
        controls: Expert commands ``(S, m)`` (the labels, every control of the task).
        states: Full states ``(S, n)``.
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


ARRAYS = ("observations", "controls", "states", "times", "episodes")
"""The arrays of a demonstrations file (beside ``config_yaml``)."""


class _EpisodeRunner:
    """Runs demonstration episodes on one expert diagram (one per process); Drake's integrator
    settings travel to a worker as YAML text (they do not pickle)."""

    def __init__(self, task: Task, mpc: MpcConfig, simulator_yaml: str, duration: float):
        self.simulator = yaml_load_typed(schema=SimulatorConfig, data=simulator_yaml)
        self.task, self.duration = task, duration
        scale = task.demonstration_noise_scale
        self.noise = DartNoise(mpc.period, 0.0, mpc.force_limit, scale=scale)
        expert = task.make_expert(config=mpc)
        self.loop = MakeClosedLoopDiagram(task, expert, mpc.period, actuator=self.noise)

    def __call__(self, episode: tuple[int, np.ndarray, float, int]) -> dict[str, np.ndarray]:
        index, start, noise_std, noise_seed = episode
        loop, noise = self.loop, self.noise
        simulator = loop.create_simulator(start, None, self.simulator, initialize=False)
        context = simulator.get_mutable_context()
        noise.set_noise(noise.GetMyMutableContextFromRoot(context), noise_std, noise_seed)
        simulator.Initialize()
        simulator.AdvanceTo(self.duration)
        logs = loop.logs(simulator.get_context())
        count = logs["control"].shape[0]
        states = logs["state"][:count]
        return {
            "observations": self.task.observe(states),
            "controls": logs["control"].reshape(count, self.task.num_controls),
            "states": states,
            "times": logs["time"][:count],
            "episodes": np.full(count, index),
        }


def demonstration_setup(
    task: Task, config: DemonstrationConfig, mpc: MpcConfig, simulator: SimulatorConfig
) -> DemonstrationSetup:
    """The setup record of demonstrations of ``task`` (what their cache keys cover)."""
    return DemonstrationSetup(config, canonical(task.settings()), mpc, simulator)


def collect_demonstrations(
    task: Task,
    config: DemonstrationConfig,
    mpc: MpcConfig,
    simulator: SimulatorConfig | None = None,
    progress: bool = True,
    workers: int = 1,
) -> Demonstrations:
    """Runs the expert episodes of ``task`` and returns their samples.

    Every episode's start and noise are drawn up front from ``config.seed``, so the data are
    identical for any number of ``workers`` (processes, each with its own diagram).

    Args:
        task: The task (its starts, observation, expert and noise scale).
        config: How many episodes, how long, how noisy.
        mpc: The expert's settings (its period is the loop's, its force limit bounds the
            noisy control).
        simulator: Drake's integrator settings (default: the task's).
        progress: Show a progress bar.
        workers: Workers (processes, or Ray actors with ``--backend ray``).
    """
    config.validate()
    check_workers(workers)
    simulator = task.simulator_config() if simulator is None else simulator
    setup = demonstration_setup(task, config, mpc, simulator)
    rng = np.random.default_rng(config.seed)
    episodes = []
    for index in range(config.episodes):
        start = task.draw_demonstration_start(rng)
        noise_std = float(rng.uniform(0.0, config.noise_std_max))
        episodes.append((index, start, noise_std, int(rng.integers(2**31))))
    setup_yaml = yaml_dump_typed(setup)
    simulator_yaml = yaml_dump_typed(simulator)
    make_runner = functools.partial(_EpisodeRunner, task, mpc, simulator_yaml, config.duration)
    description = "demonstrations" if progress else None
    results = run_ordered(make_runner, episodes, workers, description)
    arrays = {key: np.concatenate([r[key] for r in results]) for key in results[0]}
    return Demonstrations(config_yaml=setup_yaml, **arrays)


def save_demonstrations(path: str | Path, demonstrations: Demonstrations) -> Path:
    """Writes ``.npz`` (arrays + config YAML) atomically."""
    buffer = io.BytesIO()
    arrays = {name: getattr(demonstrations, name) for name in ARRAYS}
    np.savez_compressed(buffer, **arrays, config_yaml=np.array(demonstrations.config_yaml))
    with atomic_path(path) as temporary:
        temporary.write_bytes(buffer.getvalue())
    return Path(path)


def load_demonstrations(path: str | Path) -> Demonstrations:
    """Reads what ``save_demonstrations`` wrote; raises ValueError naming a missing array."""
    with reading(path, "demonstrations file (.npz)"), np.load(path, allow_pickle=False) as data:
        missing = {*ARRAYS, "config_yaml"} - set(data.files)
        if missing:
            raise ValueError(f"{path}: not a demonstrations file, missing {sorted(missing)}")
        arrays = {name: data[name] for name in ARRAYS}
        return Demonstrations(config_yaml=str(data["config_yaml"]), **arrays)


def demonstration_config_from_yaml(text: str) -> DemonstrationSetup:
    """Parses the YAML stored with demonstrations."""
    return yaml_load_typed(schema=DemonstrationSetup, data=text)
