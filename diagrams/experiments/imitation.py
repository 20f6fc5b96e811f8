"""Batch imitation of the MPC-DDP expert by a Bayesian MLP, and what its uncertainty is worth.

``run_imitation`` goes from nothing to a trained, evaluated policy:

1. demonstrations from the expert (``diagrams.study.demonstrations``), plus held-out episodes with
   another seed;
2. training (``systems.learning.train_bayesian_policy``: Concrete Dropout, heteroscedastic
   loss, early stopping on validation NLL), checkpointed atomically;
3. held-out imitation RMSE and the coverage of the 95% predictive interval;
4. the learner alone from seeded hanging starts (switch threshold ``inf``: the expert idles);
5. AUROC of the uncertainty (total, epistemic, aleatoric) between nominal-mass runs and the
   window after the cart mass changes;
6. the expert's compute in a hybrid run handing over at a fixed time, against expert-only.

Outputs in ``output_dir``: ``demonstrations.npz``, ``policy.pt``, ``metrics.json``,
``report.md``, ``training.png``, ``uncertainty.png``.
"""

import dataclasses
import logging
import time
from pathlib import Path

import numpy as np
import torch
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from tqdm import tqdm

from diagrams.builders import MakeCartPoleDiagram, SimulationConfig, is_success
from diagrams.hybrid import Disturbance, HybridRollout
from diagrams.study.demonstrations import (
    DemonstrationConfig,
    collect_demonstrations,
    load_demonstrations,
    save_demonstrations,
)
from diagrams.study.outputs import save_figure, write_json, write_text
from diagrams.study.statistics import auroc, draw_hanging_start, interval_coverage
from systems.control.mpc import DdpMpcController, MpcConfig
from systems.learning import (
    BayesianMLPConfig,
    MCPrediction,
    TrainingConfig,
    load_checkpoint,
    mc_predict,
    save_checkpoint,
    train_bayesian_policy,
)
from systems.policy import PolicyConfig
from systems.switch import UNCERTAINTY_NAMES

_LOG = logging.getLogger(__name__)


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

    trials: int = 100  # the 100 seeded trials
    duration: float = 8.0  # the task's episode length
    seed: int = 1000  # evaluation starts never coincide with demonstration starts
    num_samples_heldout: int = 50  # the policy's own K
    disturbance_cart_mass: float = 0.1  # the paper's hardest scenario
    disturbance_time_range: list[float] = dataclasses.field(
        default_factory=lambda: [0.2, 1.0]
    )  # during the swing-up, when full force on a light cart throws it off the rail
    disturbance_window: float = 1.0  # the "1 s after the cart mass changes"
    auroc_runs: int = 20  # 20 x 50 disturbed samples against 20 x 400 nominal ones
    handover_time: float = 4.0  # the hybrid run
    compute_runs: int = 3  # a few starts smooth the wall-clock comparison


@dataclasses.dataclass
class ImitationConfig:
    """The imitation experiment.

    Attributes:
        output_dir: Where everything is written.
        demonstrations: Training demonstrations.
        heldout: Held-out demonstrations (another seed) for RMSE and calibration.
        network: Architecture.
        training: Optimiser and early stopping.
        training_seed: Seed of initialisation, split, shuffling and masks.
        policy: The policy system (K, rate).
        mpc: The run-time expert.
        simulation: Integrator settings.
        evaluation: The checks.
        reuse: Reuse ``demonstrations.npz`` / ``policy.pt`` found in ``output_dir`` when they
            were made with the same config.
        workers: Demonstration processes (the data do not depend on it).
        training_threads: Torch threads for training. A config value, not ``workers``: the
            weights depend on the thread count (floating-point reductions), so it is part of
            the checkpoint's stamp; for a given count they are the same run to run.
    """

    output_dir: str = "results/imitation"
    demonstrations: DemonstrationConfig = dataclasses.field(default_factory=DemonstrationConfig)
    heldout: DemonstrationConfig = dataclasses.field(
        default_factory=lambda: DemonstrationConfig(episodes=15, seed=1)
    )  # 6000 held-out samples: the coverage's standard error is ~0.3%
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)
    training: TrainingConfig = dataclasses.field(
        default_factory=lambda: TrainingConfig(learning_rate=2e-3, max_epochs=250, patience=40)
    )  # a higher rate converges in ~170 epochs; patience rides out dropout noise
    training_seed: int = 0
    policy: PolicyConfig = dataclasses.field(default_factory=PolicyConfig)
    mpc: MpcConfig = dataclasses.field(default_factory=MpcConfig)
    simulation: SimulationConfig = dataclasses.field(default_factory=SimulationConfig)
    evaluation: ImitationEvaluationConfig = dataclasses.field(
        default_factory=ImitationEvaluationConfig
    )
    reuse: bool = True  # a re-run after an interruption skips finished stages
    workers: int = 2  # demonstration processes (the data do not depend on it)
    training_threads: int = 2  # this machine's cores; 1 -> 2 measured 16.4 -> 13.6 s / 12 epochs


def load_imitation_config(path: str | None) -> ImitationConfig:
    """The default config, overridden by the YAML file at ``path`` if given."""
    if path is None:
        return ImitationConfig()
    return yaml_load_typed(schema=ImitationConfig, filename=path, defaults=ImitationConfig())


def demonstrations_stage(
    config: DemonstrationConfig, path: Path, reuse: bool, progress: bool, workers: int = 1
):
    """Loads ``path`` if it was made from the same config, else collects and saves."""
    expected = yaml_dump_typed(config)
    if reuse and path.exists():
        demonstrations = load_demonstrations(path)
        if demonstrations.config_yaml == expected:
            return demonstrations
    demonstrations = collect_demonstrations(config, progress=progress, workers=workers)
    save_demonstrations(path, demonstrations)
    return demonstrations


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
    stamp = yaml_dump_typed(config.network) + yaml_dump_typed(config.training)
    stamp += demonstrations.config_yaml + f"seed: {config.training_seed}\n"
    stamp += f"training_threads: {config.training_threads}\n"
    if config.reuse and path.exists():
        model, extra = load_checkpoint(path)
        if extra.get("stamp") == stamp:
            return model, extra["summary"]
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
    save_checkpoint(path, result.model, {"stamp": stamp, "summary": summary})
    return result.model, summary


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


def learner_alone(rollout: HybridRollout, evaluation: ImitationEvaluationConfig, progress: bool):
    """The learner from seeded hanging starts, no switch: success count and failures."""
    rng = np.random.default_rng(evaluation.seed)
    successes, failures, walls = 0, [], []
    for trial in tqdm(range(evaluation.trials), desc="learner alone", disable=not progress):
        start = draw_hanging_start(rng)
        result = rollout.run(start, evaluation.duration, policy_seed=evaluation.seed + trial)
        successes += result.success
        walls.append(result.wall_s)
        if not result.success:
            failures.append({"trial": trial, "start": start, "final_state": result.final_state})
    return {
        "trials": evaluation.trials,
        "successes": int(successes),
        "failures": failures,
        "realtime_factor_median": float(evaluation.duration / np.median(walls)),
    }


def uncertainty_separation(
    rollout: HybridRollout, evaluation: ImitationEvaluationConfig, progress: bool
):
    """AUROC of each uncertainty: nominal runs (negatives) vs the disturbed window (positives).

    Returns the metrics and one disturbed run's logs (for the figure).
    """
    rng = np.random.default_rng(evaluation.seed + 1)
    nominal = [[] for _ in UNCERTAINTY_NAMES]
    disturbed = [[] for _ in UNCERTAINTY_NAMES]
    disturbed_successes = 0
    example = None
    low, high = evaluation.disturbance_time_range
    for run in tqdm(range(evaluation.auroc_runs), desc="uncertainty runs", disable=not progress):
        start = draw_hanging_start(rng)
        disturbance_time = float(rng.uniform(low, high))
        seed = evaluation.seed + 10_000 + run
        clean = rollout.run(start, evaluation.duration, policy_seed=seed)
        shaken = rollout.run(
            start,
            evaluation.duration,
            disturbance=Disturbance(disturbance_time, evaluation.disturbance_cart_mass),
            policy_seed=seed,
        )
        disturbed_successes += shaken.success
        times = shaken.logs["time"][: shaken.logs["uncertainty"].shape[0]]
        window = (times >= disturbance_time) & (
            times < disturbance_time + evaluation.disturbance_window
        )
        for i in range(len(UNCERTAINTY_NAMES)):
            nominal[i].extend(clean.logs["uncertainty"][:, i])
            disturbed[i].extend(shaken.logs["uncertainty"][window, i])
        if example is None:
            example = (clean.logs, shaken.logs, disturbance_time)
    finite = {
        name: (
            np.nan_to_num(np.asarray(nominal[i]), posinf=1e12),
            np.nan_to_num(np.asarray(disturbed[i]), posinf=1e12),
        )
        for i, name in enumerate(UNCERTAINTY_NAMES)
    }
    metrics = {
        "runs": evaluation.auroc_runs,
        "disturbance_cart_mass": evaluation.disturbance_cart_mass,
        "disturbance_time_range": list(evaluation.disturbance_time_range),
        "learner_success_after_disturbance": int(disturbed_successes),
        "auroc": {name: auroc(*finite[name]) for name in UNCERTAINTY_NAMES},
        "median_nominal": {name: float(np.median(finite[name][0])) for name in UNCERTAINTY_NAMES},
        "median_disturbed": {name: float(np.median(finite[name][1])) for name in UNCERTAINTY_NAMES},
    }
    return metrics, example


def expert_compute(rollout: HybridRollout, config: ImitationConfig, progress: bool) -> dict:
    """Expert solve time of hybrid runs handing over at ``handover_time`` vs expert-only runs."""
    evaluation = config.evaluation
    rng = np.random.default_rng(evaluation.seed + 2)
    hybrid_ms, expert_ms, hybrid_success, expert_success, handovers = [], [], 0, 0, []
    expert = DdpMpcController(config.mpc, rollout.plant_params)
    expert_loop = MakeCartPoleDiagram(expert, rollout.plant_params, config.mpc.period)
    for run in tqdm(range(evaluation.compute_runs), desc="expert compute", disable=not progress):
        start = draw_hanging_start(rng)
        # Threshold 0 armed at the hand-over time: the first tick from then on hands over.
        hybrid = rollout.run(
            start,
            evaluation.duration,
            threshold=0.0,
            arm_time=evaluation.handover_time,
            policy_seed=run,
        )
        hybrid_ms.append(hybrid.expert_solve_ms)
        hybrid_success += hybrid.success
        handovers.append(hybrid.handover_time)
        expert.reset_statistics()
        simulator = expert_loop.create_simulator(start, None, config.simulation)
        simulator.AdvanceTo(evaluation.duration)
        expert_ms.append(float(np.sum(expert.statistics.solve_ms)))
        expert_success += is_success(expert_loop.logs(simulator.get_context())["state"][-1])
    return {
        "runs": evaluation.compute_runs,
        "handover_time_requested": evaluation.handover_time,
        "handover_times": handovers,
        "hybrid_expert_solve_ms": float(np.sum(hybrid_ms)),
        "expert_only_solve_ms": float(np.sum(expert_ms)),
        "ratio": float(np.sum(hybrid_ms) / np.sum(expert_ms)),
        "hybrid_successes": int(hybrid_success),
        "expert_only_successes": int(expert_success),
    }


def _plot_training(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    history = summary["history"]
    figure, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    axes[0].plot(history["epoch"], history["val_nll"], label="validation NLL")
    axes[0].axvline(summary["best_epoch"], color="grey", ls=":", label="best epoch")
    axes[0].set_xlabel("epoch")
    axes[0].set_ylabel("Gaussian NLL [nats]")
    axes[0].legend()
    probabilities = np.asarray(history["dropout_probabilities"])
    for layer in range(probabilities.shape[1]):
        axes[1].semilogy(history["epoch"], probabilities[:, layer], label=f"layer {layer}")
    axes[1].axhline(summary["initial_dropout_probability"], color="grey", ls=":", label="init")
    axes[1].set_xlabel("epoch")
    axes[1].set_ylabel("dropout probability p")
    axes[1].legend()
    figure.suptitle("Concrete-Dropout BayesianMLP trained on MPC-DDP demonstrations")
    save_figure(figure, path)


def _plot_uncertainty(example, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    clean, shaken, disturbance_time = example
    figure, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for logs, label in ((clean, "nominal mass"), (shaken, "mass -> 0.1")):
        count = logs["uncertainty"].shape[0]
        times = logs["time"][:count]
        axes[0].plot(times, logs["state"][:count, 0], label=label)
        axes[1].semilogy(times, logs["uncertainty"][:, 1], label=f"epistemic, {label}")
        axes[2].semilogy(times, logs["uncertainty"][:, 2], label=f"aleatoric, {label}")
    for axis in axes:
        axis.axvline(disturbance_time, color="red", ls=":")
        axis.legend(fontsize=8)
    axes[0].set_ylabel("x [m]")
    axes[1].set_ylabel("variance [N^2]")
    axes[2].set_ylabel("variance [N^2]")
    axes[2].set_xlabel("time [s]")
    axes[0].set_title("Learner alone: uncertainty before and after the cart-mass change")
    save_figure(figure, path)


def run_imitation(config: ImitationConfig, progress: bool = True) -> dict:
    """Runs every stage, writes the outputs, returns the metrics."""
    output = Path(config.output_dir)
    output.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    stage_seconds = {}
    start = time.perf_counter()
    demonstrations = demonstrations_stage(
        config.demonstrations,
        output / "demonstrations.npz",
        config.reuse,
        progress,
        config.workers,
    )
    heldout = demonstrations_stage(
        config.heldout,
        output / "heldout_demonstrations.npz",
        config.reuse,
        progress,
        config.workers,
    )
    stage_seconds["demonstrations"] = time.perf_counter() - start
    start = time.perf_counter()
    model, training = training_stage(config, demonstrations, output / "policy.pt", progress)
    stage_seconds["training"] = time.perf_counter() - start
    rollout = HybridRollout(
        model,
        config.policy,
        config.mpc,
        plant=config.demonstrations.plant,
        simulation=config.simulation,
        terminate_off_rail=False,  # the checks judge the state at T (the foundation test)
    )
    start = time.perf_counter()
    metrics = {
        "demonstrations": {
            "samples": len(demonstrations),
            "episodes": config.demonstrations.episodes,
        },
        "training": {k: v for k, v in training.items() if k != "history"},
        "heldout": heldout_metrics(
            model, heldout, config.evaluation.num_samples_heldout, config.training_seed
        ),
    }
    metrics["learner_alone"] = learner_alone(rollout, config.evaluation, progress)
    separation, example = uncertainty_separation(rollout, config.evaluation, progress)
    metrics["uncertainty_separation"] = separation
    metrics["expert_compute"] = expert_compute(rollout, config, progress)
    stage_seconds["evaluation"] = time.perf_counter() - start
    metrics["stage_seconds"] = stage_seconds
    write_json(output / "metrics.json", metrics)
    write_text(output / "config.yaml", yaml_dump_typed(config))
    _plot_training(training, output / "training.png")
    _plot_uncertainty(example, output / "uncertainty.png")
    write_text(output / "report.md", _report(metrics))
    return metrics


def _report(metrics: dict) -> str:
    heldout = metrics["heldout"]
    alone = metrics["learner_alone"]
    separation = metrics["uncertainty_separation"]
    compute = metrics["expert_compute"]
    training = metrics["training"]
    handover = compute["handover_time_requested"]
    probabilities = ", ".join(f"{p:.4f}" for p in training["dropout_probabilities"])
    rows = "\n".join(
        f"| {name} | {separation['auroc'][name]:.3f} | {separation['median_nominal'][name]:.4g} "
        f"| {separation['median_disturbed'][name]:.4g} |"
        for name in UNCERTAINTY_NAMES
    )
    return f"""# Bayesian imitation of the MPC-DDP expert

{metrics["demonstrations"]["samples"]} demonstration samples; training stopped at epoch
{training["epochs_run"]} (best {training["best_epoch"]}), validation NLL
{training["validation_nll"]:.3f}.

| check | result |
|---|---|
| learner alone, seeded hanging starts | {alone["successes"]} / {alone["trials"]} |
| held-out force RMSE (label std {heldout["label_std"]:.2f} N) | {heldout["rmse"]:.3f} N |
| held-out labels inside the 95% predictive interval | {heldout["coverage_95"]:.3f} |
| learned dropout p per layer (init {training["initial_dropout_probability"]}) | {probabilities} |
| expert solve time, hand-over at {handover} s / expert only | {compute["ratio"]:.2f} |

Uncertainty, nominal runs vs the {separation["disturbance_time_range"]} s window's
disturbance (cart mass {separation["disturbance_cart_mass"]}), 1 s after it:

| uncertainty | AUROC | median nominal | median disturbed |
|---|---|---|---|
{rows}

Learner alone after the disturbance: {separation["learner_success_after_disturbance"]} /
{separation["runs"]} succeed — the reason to hand control back.

Figures: `training.png` (validation NLL, dropout p per layer), `uncertainty.png` (one run with
and without the disturbance).
"""


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    import argparse

    parser = argparse.ArgumentParser(description="Bayesian imitation of the MPC-DDP expert.")
    parser.add_argument("--config", help="YAML overriding the default ImitationConfig")
    parser.add_argument("--output", help="output folder (overrides output_dir)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    config = load_imitation_config(args.config)
    if args.output:
        config.output_dir = args.output
    metrics = run_imitation(config)
    print(
        f"learner alone {metrics['learner_alone']['successes']}/"
        f"{metrics['learner_alone']['trials']}, coverage {metrics['heldout']['coverage_95']:.3f},"
        f" AUROC total {metrics['uncertainty_separation']['auroc']['total']:.3f}"
    )
    print(f"outputs written to {Path(config.output_dir).resolve()}")


if __name__ == "__main__":
    main()
