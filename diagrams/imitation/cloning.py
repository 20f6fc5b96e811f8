"""Behaviour cloning of the expert for any task: the demonstrations stage, the training stage
and the held-out metrics every job shares, with the imitation settings they read.

``ImitationConfig`` holds the learner's side of a job (counts, noise scales, network and
training); the task supplies its starts, observation and noise units, the job its expert and
loop. ``demonstrations_stage`` and ``training_stage`` reuse what a previous run left in the
output folder when it was made from the same settings.
"""

import dataclasses
import time
from pathlib import Path

import numpy as np
import torch
from pydrake.systems.analysis import SimulatorConfig

from diagrams.algorithms.statistics import interval_coverage
from diagrams.imitation.demonstrations import (
    DemonstrationConfig,
    Demonstrations,
    collect_demonstrations,
    demonstration_setup,
)
from diagrams.runtime.cache import ArtifactCache, settings_key
from diagrams.tasks.base import Task
from systems.control.mpc import MpcConfig
from systems.learning import (
    BayesianMLPConfig,
    MCPrediction,
    TrainingConfig,
    mc_predict,
    train_bayesian_policy,
)
from systems.validation import (
    check_config_tree,
    check_count,
    check_probability,
)


@dataclasses.dataclass
class NetworkConfig:
    """The Bayesian MLP's architecture.

    Attributes:
        hidden_sizes: Widths of the hidden layers.
        activation: Hidden activation.
        init_dropout_p: Initial dropout probability of every layer (then learned).
    """

    hidden_sizes: list[int] = dataclasses.field(
        default_factory=lambda: [256, 256]
    )  # two wide layers imitated the expert best of the sizes tried
    activation: str = "relu"  # piecewise-linear, like the expert's saturated control
    init_dropout_p: float = 0.1  # Gal et al.'s initial value

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        if not self.hidden_sizes:
            raise ValueError("NetworkConfig.hidden_sizes must name at least one layer, got []")
        for index, width in enumerate(self.hidden_sizes):
            check_count("NetworkConfig", **{f"hidden_sizes[{index}]": width})
        check_probability("NetworkConfig", init_dropout_p=self.init_dropout_p)


@dataclasses.dataclass
class ImitationConfig:
    """The learner's side of a job, for any task: how many demonstrations, how noisy, and how
    the network is trained (the task, its expert and its loop are the job's).

    Attributes:
        demonstrations: Training demonstrations.
        heldout: Held-out demonstrations (another seed) for RMSE and calibration.
        network: Architecture.
        training: Optimiser and early stopping.
        training_seed: Seed of initialisation, split, shuffling and masks.
        training_threads: Torch threads for training. A config value, not a worker count: the
            weights depend on the thread count (floating-point reductions), so it is part of
            the checkpoint's key; for a given count they are the same run to run.
        learned_controls: The controls the learner supplies (indices into the task's control
            vector; empty: all of them). The rally car's learner steers: ``[0]``.
    """

    demonstrations: DemonstrationConfig = dataclasses.field(default_factory=DemonstrationConfig)
    heldout: DemonstrationConfig = dataclasses.field(
        default_factory=lambda: DemonstrationConfig(episodes=15, seed=1)
    )  # 6000 held-out samples: the coverage's standard error is ~0.3%
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)
    training: TrainingConfig = dataclasses.field(
        default_factory=lambda: TrainingConfig(learning_rate=2e-3, max_epochs=250, patience=40)
    )  # a higher rate converges in ~170 epochs; patience rides out dropout noise
    training_seed: int = 0
    training_threads: int = 2  # this machine's cores; 1 -> 2 measured 16.4 -> 13.6 s / 12 epochs
    learned_controls: list[int] = dataclasses.field(default_factory=list)

    def validate(self, num_controls: int | None = None) -> None:
        """Raises ValueError naming the first bad field (``num_controls``: the task's, to check
        ``learned_controls`` against)."""
        check_config_tree(self, "ImitationConfig")
        self.demonstrations.validate()
        self.heldout.validate()
        self.network.validate()
        self.training.validate()
        if not (isinstance(self.training_threads, int) and self.training_threads >= 1):
            raise ValueError(
                "ImitationConfig.training_threads must be an int >= 1, got "
                f"{self.training_threads!r}"
            )
        if len(set(self.learned_controls)) != len(self.learned_controls):
            raise ValueError(
                f"ImitationConfig.learned_controls repeats a control: {self.learned_controls}"
            )
        for index in self.learned_controls:
            if num_controls is not None and not 0 <= index < num_controls:
                raise ValueError(
                    f"ImitationConfig.learned_controls names control {index}; the task has "
                    f"{num_controls} (indices 0..{num_controls - 1})"
                )

    def label_columns(self, num_controls: int) -> list[int]:
        """The columns of the demonstrations' controls the learner is trained on."""
        return list(self.learned_controls) or list(range(num_controls))


def demonstrations_stage(
    task: Task,
    config: DemonstrationConfig,
    loop: tuple[MpcConfig, SimulatorConfig],
    path: Path,
    reuse: bool,
    progress: bool,
    workers: int = 1,
) -> Demonstrations:
    """The demonstrations of ``config`` for ``task`` in the closed loop ``loop = (mpc,
    simulator)``: read from ``path`` when it holds them (same key), else collected and saved
    there."""
    mpc, simulator = loop

    def collect() -> dict[str, np.ndarray]:
        collected = collect_demonstrations(task, config, mpc, simulator, progress, workers)
        arrays = {f.name: getattr(collected, f.name) for f in dataclasses.fields(collected)}
        return arrays | {"config_yaml": np.array(collected.config_yaml)}

    setup = demonstration_setup(task, config, mpc, simulator)
    key = settings_key(setup=setup)
    arrays = ArtifactCache(reuse).arrays(path, key, collect)
    return Demonstrations(**(arrays | {"config_yaml": str(arrays["config_yaml"])}))


def demonstration_stages(
    task: Task,
    config: ImitationConfig,
    loop: tuple[MpcConfig, SimulatorConfig],
    output: Path,
    reuse: bool,
    progress: bool,
    workers: int,
) -> tuple[Demonstrations, Demonstrations]:
    """The training and the held-out demonstrations of ``config`` for ``task`` in ``output``."""
    return tuple(
        demonstrations_stage(task, part, loop, output / name, reuse, progress, workers)
        for part, name in (
            (config.demonstrations, "demonstrations.npz"),
            (config.heldout, "heldout_demonstrations.npz"),
        )
    )


def training_summary(result, seconds: float) -> dict:
    """The plain-type figures of a ``TrainingResult`` that checkpoints and metrics keep."""
    return {
        "train_seconds": seconds,
        "epochs_run": result.epochs_run,
        "best_epoch": result.best_epoch,
        "stopped_early": result.stopped_early,
        "validation_nll": result.val_nll,
        "num_train": result.num_train,
        "num_validation": result.num_val,
        "dropout_probabilities": [float(p) for p in result.dropout_probabilities],
    }


def training_stage(
    config: ImitationConfig, demonstrations, path: Path, reuse: bool, progress: bool
):
    """Trains (or reuses) the policy on the ``config.learned_controls`` of the demonstrations'
    labels; returns ``(model, training summary)``."""
    key = settings_key(
        network=config.network,
        training=config.training,
        demonstrations=demonstrations.config_yaml,
        seed=config.training_seed,
        threads=config.training_threads,
        controls=config.label_columns(demonstrations.controls.shape[1]),
    )
    model, extra = ArtifactCache(reuse).checkpoint(
        path, key, lambda: _fit(config, demonstrations, progress)
    )
    return model, extra["summary"]


def _fit(config: ImitationConfig, demonstrations, progress: bool):
    """Trains the Bayesian MLP on the demonstrations: ``(model, {"summary": ...})``."""
    labels = demonstrations.controls[:, config.label_columns(demonstrations.controls.shape[1])]
    network = BayesianMLPConfig(
        input_dim=demonstrations.observations.shape[1],
        output_dim=labels.shape[1],
        hidden_sizes=tuple(config.network.hidden_sizes),
        activation=config.network.activation,
        init_dropout_p=config.network.init_dropout_p,
    )
    start = time.perf_counter()
    threads = torch.get_num_threads()
    torch.set_num_threads(config.training_threads)
    try:
        result = train_bayesian_policy(
            network,
            demonstrations.observations,
            labels,
            config.training,
            seed=config.training_seed,
            progress=progress,
        )
    finally:
        torch.set_num_threads(threads)
    summary = training_summary(result, time.perf_counter() - start) | {
        "initial_dropout_probability": config.network.init_dropout_p,
        "history": {
            "epoch": [int(e) for e in result.history.epoch],
            "val_nll": [float(v) for v in result.history.val_nll],
            "train_loss": [float(v) for v in result.history.train_loss],
            "dropout_probabilities": [
                [float(p) for p in ps] for ps in result.history.dropout_probabilities
            ],
        },
    }
    return result.model, {"summary": summary}


def predict_in_chunks(
    model: torch.nn.Module,
    observations: np.ndarray,
    num_samples: int,
    seed: int,
    predict=mc_predict,
    chunk: int = 2048,
) -> MCPrediction:
    """``predict(model, x, K)`` over ``observations`` in chunks (bounded memory), seeded."""
    parts = []
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for begin in range(0, len(observations), chunk):
            x = torch.as_tensor(observations[begin : begin + chunk], dtype=torch.float32)
            parts.append(predict(model, x, num_samples))
    return MCPrediction.concatenate(parts)


def heldout_metrics(
    model: torch.nn.Module, demonstrations, num_samples: int, seed: int, predict=mc_predict
) -> dict:
    """Imitation RMSE and 95%-interval coverage of the expert's held-out labels.

    ``predict`` is the Monte-Carlo scheme (``mc_predict``, or ``mc_predict_head`` for images).
    """
    prediction = predict_in_chunks(
        model, demonstrations.observations, num_samples, seed, predict=predict
    )
    return prediction_metrics(prediction, demonstrations.controls)


def prediction_metrics(prediction: MCPrediction, controls: np.ndarray) -> dict:
    """RMSE, MAE and interval coverage of a prediction against the expert labels ``(S, 1)``."""
    mean = prediction.mean.numpy()[:, 0]
    target = controls[:, 0]
    error = mean - target
    return {
        "samples": int(target.size),
        "rmse": float(np.sqrt(np.mean(error**2))),
        "mae": float(np.mean(np.abs(error))),
        "label_std": float(np.std(target)),
        "coverage_95": interval_coverage(mean, prediction.total.numpy()[:, 0], target),
        "coverage_95_epistemic_only": interval_coverage(
            mean, prediction.epistemic.numpy()[:, 0], target
        ),
        "mean_epistemic": float(prediction.epistemic.mean()),
        "mean_aleatoric": float(prediction.aleatoric.mean()),
    }
