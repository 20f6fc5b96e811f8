"""What the expert's model knows of a plant change: the ``ExpertModel`` variant of a config.

A job's config names one of three, as a typed variant (``!IdentifiedModel {}`` in YAML):

* ``ToldModel``: a plant change sets the expert's model too (the paper's setting: its expert
  has the simulator's model); the reproduction's default and a reference arm;
* ``NominalModel``: the expert plans with the nominal parameters throughout, told nothing;
* ``IdentifiedModel``: nobody tells it, but the expert identifies the plant online
  (``systems.control.adaptive_expert.AdaptiveExpert`` with the task's identifier,
  ``task.make_identifier``); what a deployed switch can count on.

``ExpertConfig`` pairs it with the controller's settings; ``make_expert(task, mpc, model)``
builds the expert a loop gets; ``is_told(model)`` is what a parameter change's
``expert_knows`` takes.
"""

import dataclasses

from pydrake.systems.framework import System

from systems.control.adaptive_expert import AdaptiveExpert
from systems.control.mpc import DdpMpcController, MpcConfig
from systems.learning.identification import IdentificationConfig


@dataclasses.dataclass
class ToldModel:
    """A plant change sets the expert's model to the new parameters at ``t'``."""


@dataclasses.dataclass
class NominalModel:
    """The expert plans with the nominal parameters throughout."""


@dataclasses.dataclass
class IdentifiedModel:
    """The expert's model comes from online identification every control period.

    Attributes:
        identification: The identifier's settings.
        model_change_tolerance: The expert re-plans from fresh guesses when a parameter moves
            by more than this fraction (``MpcConfig.model_change_tolerance``; a converged
            estimate moves a little every tick).
    """

    identification: IdentificationConfig = dataclasses.field(default_factory=IdentificationConfig)
    model_change_tolerance: float = 0.01

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        self.identification.validate()
        if not 0 <= self.model_change_tolerance < 1:
            raise ValueError(
                "IdentifiedModel.model_change_tolerance must be in [0, 1), got "
                f"{self.model_change_tolerance}"
            )


ExpertModel = IdentifiedModel | ToldModel | NominalModel
"""What the expert's model knows of a plant change (a typed variant of a job's config; YAML without
a tag reads as the first, ``IdentifiedModel``)."""


@dataclasses.dataclass
class ExpertConfig:
    """An expert of a study: its MPC-DDP settings and what its model knows.

    Attributes:
        mpc: The controller's settings.
        model: Told, nominal or identified online.
    """

    mpc: MpcConfig = dataclasses.field(default_factory=MpcConfig)
    model: ExpertModel = dataclasses.field(default_factory=ToldModel)

    def validate(self, num_states: int = 4) -> None:
        """Raises ValueError naming the bad field."""
        self.mpc.validate(num_states)
        if isinstance(self.model, IdentifiedModel):
            self.model.validate()


def is_told(model: ExpertModel) -> bool:
    """Whether a plant change sets this expert's model (``PlantParameterChange.expert_knows``)."""
    return isinstance(model, ToldModel)


def make_expert(task, mpc: MpcConfig, model: ExpertModel) -> System:
    """``task``'s MPC-DDP expert with ``mpc``, adaptive when ``model`` is ``IdentifiedModel``
    (then ``task.make_identifier`` supplies the identifier at ``mpc.period``)."""
    if not isinstance(model, IdentifiedModel):
        return task.make_expert(config=mpc)
    model.validate()
    if not hasattr(task, "make_identifier"):
        raise ValueError(
            f"IdentifiedModel: the {task.name} task has no online identifier (make_identifier)"
        )
    planned = dataclasses.replace(mpc, model_change_tolerance=model.model_change_tolerance)
    expert = task.make_expert(config=planned)
    if not isinstance(expert, DdpMpcController):
        raise ValueError(f"IdentifiedModel needs a DdpMpcController expert, got {expert}")
    return AdaptiveExpert(expert, task.make_identifier(model.identification, mpc.period))


__all__ = [
    "ExpertConfig",
    "ExpertModel",
    "IdentifiedModel",
    "NominalModel",
    "ToldModel",
    "is_told",
    "make_expert",
]
