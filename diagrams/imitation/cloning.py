"""Behaviour cloning of the expert: the demonstrations stage, the training stage and the
held-out metrics every job shares, with the imitation settings they read.

``ImitationConfig`` holds the learner's side of a job (demonstrations, held-out episodes,
network, training, policy, expert, integrator); ``demonstrations_stage`` and ``training_stage``
reuse what a previous run left in the output folder when it was made from the same settings.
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
)
from diagrams.loop_settings import share_loop_settings
from diagrams.runtime.cache import ArtifactCache, settings_key
from diagrams.tasks.cartpole import gym_simulator_config
from systems.control.mpc import MpcConfig
from systems.learning import (
    BayesianMLPConfig,
    MCPrediction,
    TrainingConfig,
    mc_predict,
    train_bayesian_policy,
)
from systems.plants.cartpole import CartPoleParams
from systems.policy import PolicyConfig
from systems.validation import (
    check_between,
    check_config_tree,
    check_count,
    check_positive,
    check_probability,
    check_window,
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
class ImitationEvaluationConfig:
    """How the trained policy is judged.

    Attributes:
        trials: Learner-alone episodes from seeded hanging starts.
        duration: Episode length (s).
        seed: Seed of the evaluation starts (disjoint from the demonstrations').
        num_samples_heldout: MC samples for the held-out metrics.
        disturbance_cart_mass: The cart mass after the disturbance (kg).
        disturbance_time_range: ``t'`` is uniform in this window (s).
        disturbance_window: Seconds after ``t'`` whose uncertainty counts as "disturbed".
        auroc_runs: Nominal and disturbed runs each for the AUROC.
        handover_time: Hand-over time (s) of the expert-compute comparison.
        compute_runs: Starts averaged in the expert-compute comparison.
    """

    trials: int = 100  # a success rate to within a few points
    duration: float = 8.0  # the task's episode length
    seed: int = 1000  # evaluation starts never coincide with demonstration starts
    num_samples_heldout: int = 50  # the policy's own K
    disturbance_cart_mass: float = 0.1  # the paper's hardest scenario
    disturbance_time_range: list[float] = dataclasses.field(
        default_factory=lambda: [0.2, 1.0]
    )  # during the swing-up, when full force on a light cart throws it off the rail
    disturbance_window: float = 1.0  # the second after the cart mass changes
    auroc_runs: int = 20  # 20 x 50 disturbed samples against 20 x 400 nominal ones
    handover_time: float = 4.0  # mid-episode: half the run on each side
    compute_runs: int = 3  # a few starts smooth the wall-clock comparison

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        owner = "ImitationEvaluationConfig"
        check_count(
            owner,
            trials=self.trials,
            num_samples_heldout=self.num_samples_heldout,
            auroc_runs=self.auroc_runs,
            compute_runs=self.compute_runs,
        )
        check_positive(
            owner,
            duration=self.duration,
            disturbance_cart_mass=self.disturbance_cart_mass,
            disturbance_window=self.disturbance_window,
        )
        check_window(
            owner, "disturbance_time_range", self.disturbance_time_range, high=self.duration
        )
        check_between(owner, 0.0, self.duration, handover_time=self.handover_time)


@dataclasses.dataclass
class ImitationConfig:
    """The imitation experiment.

    Attributes:
        output_dir: Where everything is written.
        plant: The true plant's parameters (the demonstrations' and the rollouts').
        demonstrations: Training demonstrations.
        heldout: Held-out demonstrations (another seed) for RMSE and calibration.
        network: Architecture.
        training: Optimiser and early stopping.
        training_seed: Seed of initialisation, split, shuffling and masks.
        control_period: The loop's period (s): the expert's, the policy's and the switch's.
        policy: The policy system (K, sampling); its period and force limit are the loop's.
        mpc: The expert (demonstrations and rollouts); its period and force limit are the
            loop's.
        simulator: Drake's integrator settings (Gym's explicit Euler at 0.02 s).
        evaluation: The checks.
        reuse: Reuse ``demonstrations.npz`` / ``policy.pt`` found in ``output_dir`` when they
            were made with the same config.
        workers: Demonstration processes (the data do not depend on it).
        training_threads: Torch threads for training. A config value, not ``workers``: the
            weights depend on the thread count (floating-point reductions), so it is part of
            the checkpoint's key; for a given count they are the same run to run.
    """

    output_dir: str = "results/imitation"
    plant: CartPoleParams = dataclasses.field(default_factory=CartPoleParams)
    demonstrations: DemonstrationConfig = dataclasses.field(default_factory=DemonstrationConfig)
    heldout: DemonstrationConfig = dataclasses.field(
        default_factory=lambda: DemonstrationConfig(episodes=15, seed=1)
    )  # 6000 held-out samples: the coverage's standard error is ~0.3%
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)
    training: TrainingConfig = dataclasses.field(
        default_factory=lambda: TrainingConfig(learning_rate=2e-3, max_epochs=250, patience=40)
    )  # a higher rate converges in ~170 epochs; patience rides out dropout noise
    training_seed: int = 0
    control_period: float = 0.02  # 50 Hz: the paper's 40-60 Hz band, and Gym's tau
    policy: PolicyConfig = dataclasses.field(default_factory=PolicyConfig)
    mpc: MpcConfig = dataclasses.field(default_factory=MpcConfig)
    simulator: SimulatorConfig = dataclasses.field(default_factory=gym_simulator_config)
    evaluation: ImitationEvaluationConfig = dataclasses.field(
        default_factory=ImitationEvaluationConfig
    )
    reuse: bool = True  # a re-run after an interruption skips finished stages
    workers: int = 2  # demonstration processes (the data do not depend on it)
    training_threads: int = 2  # this machine's cores; 1 -> 2 measured 16.4 -> 13.6 s / 12 epochs

    def validate(self) -> None:
        """Writes the loop's period and force limit into the boxes, then raises ValueError
        naming the first bad field."""
        check_positive("ImitationConfig", control_period=self.control_period)
        check_config_tree(self, "ImitationConfig")
        share_loop_settings(self, "ImitationConfig", self.loop_fields())
        self.plant.validate()
        self.demonstrations.validate()
        self.heldout.validate()
        self.network.validate()
        self.training.validate()
        self.mpc.validate()
        self.policy.validate()
        self.evaluation.validate()

    @staticmethod
    def loop_fields() -> dict[str, list[str]]:
        """The loop's two declarations and the box fields that copy them."""
        return {
            "control_period": ["mpc.period", "policy.period"],
            "plant.force_limit": ["mpc.force_limit", "policy.force_limit"],
        }


def demonstrations_stage(
    config: DemonstrationConfig,
    loop: tuple,
    path: Path,
    reuse: bool,
    progress: bool,
    workers: int = 1,
) -> Demonstrations:
    """The demonstrations of ``config`` in the closed loop ``loop = (plant, mpc, simulator)``:
    read from ``path`` when it holds them (same key), else collected and saved there."""
    plant, mpc, simulator = loop

    def collect() -> dict[str, np.ndarray]:
        collected = collect_demonstrations(config, progress, workers, plant, mpc, simulator)
        arrays = {f.name: getattr(collected, f.name) for f in dataclasses.fields(collected)}
        return arrays | {"config_yaml": np.array(collected.config_yaml)}

    key = settings_key(demonstrations=config, plant=plant, mpc=mpc, simulator=simulator)
    arrays = ArtifactCache(reuse).arrays(path, key, collect)
    return Demonstrations(**(arrays | {"config_yaml": str(arrays["config_yaml"])}))


def demonstration_stages(
    config: ImitationConfig, output: Path, reuse: bool, progress: bool, workers: int
) -> tuple[Demonstrations, Demonstrations]:
    """The training and the held-out demonstrations of ``config`` in ``output``."""
    loop = (config.plant, config.mpc, config.simulator)
    return tuple(
        demonstrations_stage(part, loop, output / name, reuse, progress, workers)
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


def training_stage(config: ImitationConfig, demonstrations, path: Path, progress: bool):
    """Trains (or reuses) the policy; returns ``(model, training summary)``."""
    if not (isinstance(config.training_threads, int) and config.training_threads >= 1):
        raise ValueError(
            f"ImitationConfig.training_threads must be an int >= 1, got {config.training_threads!r}"
        )
    key = settings_key(
        network=config.network,
        training=config.training,
        demonstrations=demonstrations.config_yaml,
        seed=config.training_seed,
        threads=config.training_threads,
    )
    model, extra = ArtifactCache(config.reuse).checkpoint(
        path, key, lambda: _fit(config, demonstrations, progress)
    )
    return model, extra["summary"]


def _fit(config: ImitationConfig, demonstrations, progress: bool):
    """Trains the Bayesian MLP on the demonstrations: ``(model, {"summary": ...})``."""
    network = BayesianMLPConfig(
        input_dim=demonstrations.observations.shape[1],
        output_dim=1,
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
            demonstrations.controls,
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
