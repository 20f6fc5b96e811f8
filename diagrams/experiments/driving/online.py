"""The driving expert learning on as it drives: ``AdaptiveExpert`` and the online study.

``AdaptiveExpert`` is a Drake ``Diagram`` with the ports of an expert (input ``state``, output
``control``): the MPC-DDP expert plans on the SSGP bicycle model that an
``systems.learning.online_ssgp.OnlineSsgpLearner`` keeps updating from the car's own state and
the expert's own commands, one rank-1 update per control period. It drops in wherever a
``DdpMpcController`` goes (``ExpertRollout``, ``MakeClosedLoopDiagram``).

The study drives a car whose tyres differ from those the model was fitted on (``friction``)
with the frozen model and with the learning one, from the same seeded starts, and scores each
model's one-step prediction error along the drive prequentially: at every tick the model as it
stood predicts the next acceleration before it learns from it (a frozen model never learns).
"""

import copy
import dataclasses

import numpy as np
from pydrake.systems.framework import Diagram, DiagramBuilder

from diagrams.tasks.driving import CONTROL_PERIOD, driving_mpc_config
from systems.control.mpc import DdpMpcController
from systems.learning.online_ssgp import OnlineSsgpLearner
from systems.plants.ssgp_bicycle import SsgpBicycleModel, learning_inputs
from systems.validation import check_count, check_positive


@dataclasses.dataclass
class OnlineStudyConfig:
    """The online-learning study of the driving job.

    Attributes:
        trials: Seeded starts per arm (frozen, online).
        friction: The driven car's tyre-road friction (the model was fitted at the nominal).
    """

    trials: int = 20
    friction: float = 0.55  # wet dirt: 20 % less grip than the identification laps had

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        check_count("OnlineStudyConfig", trials=self.trials)
        check_positive("OnlineStudyConfig", friction=self.friction)


class AdaptiveExpert(Diagram):
    """``expert`` planning on the vector an ``OnlineSsgpLearner`` of ``model`` outputs.

    Args:
        expert: The MPC-DDP expert on ``model`` (its ``model_parameters`` input gets wired).
        model: The fitted SSGP bicycle model the learner starts from.
        period: The learner's sampling period (s; the expert's control period).
    """

    def __init__(self, expert: DdpMpcController, model: SsgpBicycleModel, period: float) -> None:
        super().__init__()
        builder = DiagramBuilder()
        builder.AddNamedSystem("expert", expert)
        learner = builder.AddNamedSystem("learner", OnlineSsgpLearner(model, period))
        builder.ExportInput(expert.get_state_input_port(), "state")
        builder.ConnectInput("state", learner.get_state_input_port())
        builder.Connect(expert.get_control_output_port(), learner.get_control_input_port())
        builder.Connect(
            learner.get_model_parameters_output_port(), expert.get_model_parameters_input_port()
        )
        builder.ExportOutput(expert.get_control_output_port(), "control")
        builder.BuildInto(self)
        self.set_name("adaptive_expert")
        self.expert, self.learner = expert, learner

    @property
    def statistics(self):
        """The expert's ``SolveStatistics``."""
        return self.expert.statistics

    def reset_statistics(self) -> None:
        """Forgets the expert's recorded solves."""
        self.expert.reset_statistics()


def make_adaptive_expert(task, model: SsgpBicycleModel, cost=None, config=None) -> AdaptiveExpert:
    """The task's expert on ``model`` (``DrivingTask.make_expert``) with a learner wired in.

    A model that changes every tick would restart the plan every tick
    (``MpcConfig.restart_on_model_change``); one rank-1 step is a small change, so the expert
    warm-starts from its shifted plan as usual.
    """
    config = driving_mpc_config() if config is None else config
    config = dataclasses.replace(config, restart_on_model_change=False)
    return AdaptiveExpert(task.make_expert(model, (), cost, config), model, CONTROL_PERIOD)


def samples(states: np.ndarray, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A logged drive's learning samples: inputs ``(n, 5)`` at each tick with the command held
    over the next period, and the velocities' forward differences ``(n, 3)``.

    ``states`` and ``controls`` are a closed loop's aligned logs (``ClosedLoopDiagram.logs``:
    ``controls[k]`` acted on ``[t_k, t_(k+1))``), the pairs the in-loop learner sees.
    """
    count = min(len(states) - 1, len(controls))
    inputs = learning_inputs(states[:count], controls[:count])
    outputs = np.diff(states[: count + 1, 3:6], axis=0) / CONTROL_PERIOD
    return inputs, outputs


def prequential_errors(
    model: SsgpBicycleModel, inputs: np.ndarray, outputs: np.ndarray, learn: bool
) -> np.ndarray:
    """``(n, 3)`` errors of each sample's prediction by the model as it stood before the sample
    (``learn``: it then adds the sample, as the learner does; otherwise the model is fixed)."""
    if not learn:
        return model.accelerations(inputs.T).T - outputs
    model = copy.deepcopy(model)
    errors = np.empty_like(outputs)
    for k, (row, value) in enumerate(zip(inputs, outputs, strict=True)):
        errors[k] = model.accelerations(row) - value
        model.update(row, value)
    return errors


__all__ = [
    "AdaptiveExpert",
    "OnlineStudyConfig",
    "make_adaptive_expert",
    "prequential_errors",
    "samples",
]
