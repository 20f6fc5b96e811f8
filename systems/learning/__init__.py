"""Bayesian neural networks for safe imitation of an MPC expert.

Every weight layer is preceded by Concrete Dropout (Gal, Hron & Kendall 2017) and the output is
heteroscedastic (a mean and a log-variance per output): Monte-Carlo dropout gives the epistemic
variance, the log-variance head the aleatoric one, and the policy system compares their sum (or
one of them) with the switch's threshold.

Modules: ``dropout`` (the layers), ``losses``, ``prediction`` (MC dropout), ``models/`` (MLP,
DropoutVGG, perception ensemble, perception-then-control), ``training``, ``devices`` (where a
fit runs), ``checkpoints`` (atomic, weights-only, one registry of model types) and
``protocols`` (what a model offers).
The names below are re-exported for convenience.
"""

from systems.learning.checkpoints import (
    CHECKPOINT_FORMAT_VERSION,
    CheckpointError,
    build_model_from_config,
    load_checkpoint,
    register_model_type,
    save_checkpoint,
)
from systems.learning.devices import DEVICE_NAMES, device_key, resolve_device
from systems.learning.dropout import (
    ConcreteDropout,
    SpatialConcreteDropout,
    concrete_dropout_layers,
    dropout_sampling,
    set_dropout_sampling,
    set_regularizers,
    total_regularization,
)
from systems.learning.feature_novelty import FeatureNovelty
from systems.learning.losses import (
    beta_heteroscedastic_loss,
    faithful_heteroscedastic_loss,
    gaussian_nll,
    heteroscedastic_loss,
)
from systems.learning.models import (
    AuxiliaryTargetPolicy,
    BayesianMLP,
    BayesianMLPConfig,
    DropoutVGG,
    DropoutVGGConfig,
    NormalizedPolicy,
    PerceptionControlPolicy,
    PerceptionEnsemble,
)
from systems.learning.prediction import (
    MCPrediction,
    MonteCarloDropout,
    mc_predict,
    mc_predict_head,
    mc_predict_sequential,
    mean_predict,
)
from systems.learning.training import (
    TrainingConfig,
    TrainingHistory,
    TrainingResult,
    train_bayesian_policy,
)

__all__ = [
    "AuxiliaryTargetPolicy",
    "CHECKPOINT_FORMAT_VERSION",
    "BayesianMLP",
    "BayesianMLPConfig",
    "CheckpointError",
    "ConcreteDropout",
    "DropoutVGG",
    "DropoutVGGConfig",
    "FeatureNovelty",
    "MCPrediction",
    "MonteCarloDropout",
    "NormalizedPolicy",
    "PerceptionControlPolicy",
    "PerceptionEnsemble",
    "SpatialConcreteDropout",
    "TrainingConfig",
    "TrainingHistory",
    "TrainingResult",
    "beta_heteroscedastic_loss",
    "build_model_from_config",
    "concrete_dropout_layers",
    "dropout_sampling",
    "faithful_heteroscedastic_loss",
    "gaussian_nll",
    "heteroscedastic_loss",
    "load_checkpoint",
    "mc_predict",
    "mc_predict_head",
    "mc_predict_sequential",
    "mean_predict",
    "register_model_type",
    "save_checkpoint",
    "set_dropout_sampling",
    "set_regularizers",
    "total_regularization",
    "train_bayesian_policy",
    "DEVICE_NAMES",
    "device_key",
    "resolve_device",
]
