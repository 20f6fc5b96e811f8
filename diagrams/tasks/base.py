"""What a task supplies to the generic builders, the rollout and the studies: ``Task``.

A task is everything that is specific to one control problem: the plant (and how to reach its
ports and parameters), its SceneGraph geometry, the expert's model, the learner's state
observation, the start distributions (evaluation and demonstrations), the demonstration noise's
units, the expert, the success test at ``T`` and the early termination. The
builders (``diagrams.builders``), the hybrid rollout (``diagrams.hybrid``) and the studies
(``diagrams.algorithms``, ``diagrams.imitation``) are written against this protocol only, so a new
task is a plant, a module in ``diagrams/tasks`` and a config.
"""

from collections.abc import Mapping
from typing import Protocol, runtime_checkable

import numpy as np
from pydrake.geometry import SceneGraph
from pydrake.systems.analysis import SimulatorConfig
from pydrake.systems.framework import DiagramBuilder, InputPort, OutputPort, System

from systems.control.mpc import MpcConfig
from systems.plants.model import DynamicsModel


@runtime_checkable
class Task(Protocol):
    """One control problem.

    Attributes:
        name: Short name (diagram names, reports).
        num_states: Size of the plant's state output.
        num_controls: Size of the plant's control input.
        parameter_names: The plant parameters a disturbance may change.
        demonstration_noise_scale: Per control, the DART noise's standard deviation in the
            control's units per unit of a demonstration config's ``noise_std_max``.
    """

    name: str
    num_states: int
    num_controls: int
    parameter_names: tuple[str, ...]
    demonstration_noise_scale: tuple[float, ...]

    def make_plant(self) -> System:
        """A fresh plant system (its nominal parameters in its default context)."""
        ...

    def state_output(self, plant: System) -> OutputPort:
        """The plant's full-state output port."""
        ...

    def control_input(self, plant: System) -> InputPort:
        """The plant's control input port."""
        ...

    def set_plant_parameters(self, plant: System, context, values: Mapping[str, float]) -> None:
        """Sets named physical parameters in the plant's ``context``."""
        ...

    def add_geometry(self, builder: DiagramBuilder, state: OutputPort, scene: SceneGraph) -> None:
        """Registers the plant's geometry with ``scene``, posed from ``state``."""
        ...

    def expert_model(self) -> DynamicsModel:
        """The nominal model the DDP expert plans with."""
        ...

    def make_expert(self, config: MpcConfig | None = None) -> System:
        """The task's MPC-DDP expert (input ``state``, output ``control``) with ``config``
        (default: the task's own settings)."""
        ...

    def simulator_config(self) -> SimulatorConfig:
        """Drake's integrator settings the task is judged with (the true plant's)."""
        ...

    def make_state_observation(self) -> System:
        """The learner's observation box when it sees the state (input ``state``, output
        ``observation``)."""
        ...

    def observe(self, states: np.ndarray) -> np.ndarray:
        """The learner's observations ``(S, o)`` of states ``(S, n)``: what the state
        observation box outputs for each."""
        ...

    def draw_start(self, rng: np.random.Generator) -> np.ndarray:
        """One initial state of an evaluation episode."""
        ...

    def draw_demonstration_start(self, rng: np.random.Generator) -> np.ndarray:
        """One initial state of a demonstration episode (the evaluation's starts and the
        recoveries a learner may need)."""
        ...

    def settings(self) -> Mapping[str, object]:
        """What makes this task (typed configs or plain values by name): the part of a cache
        key that stands for it."""
        ...

    def is_success(self, state: np.ndarray) -> bool:
        """The terminal test at ``T``."""
        ...

    def termination(self, state: np.ndarray) -> str | None:
        """Why an episode ends now as a failure (``None``: it goes on)."""
        ...
