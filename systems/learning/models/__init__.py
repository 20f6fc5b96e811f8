"""The project's network types; importing this package registers each with the checkpoints."""

from systems.learning.models.auxiliary import AuxiliaryTargetPolicy
from systems.learning.models.ensemble import PerceptionEnsemble
from systems.learning.models.mlp import BayesianMLP, BayesianMLPConfig, NormalizedPolicy
from systems.learning.models.perception_control import PerceptionControlPolicy
from systems.learning.models.vgg import DropoutVGG, DropoutVGGConfig

__all__ = [
    "AuxiliaryTargetPolicy",
    "BayesianMLP",
    "BayesianMLPConfig",
    "DropoutVGG",
    "DropoutVGGConfig",
    "NormalizedPolicy",
    "PerceptionControlPolicy",
    "PerceptionEnsemble",
]
