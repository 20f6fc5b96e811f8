"""Batch imitation of the MPC-DDP expert by a Bayesian MLP, and what its uncertainty is worth.

``run_imitation`` goes from nothing to a trained, evaluated policy:

1. demonstrations from the expert (``diagrams.imitation.demonstrations``), plus held-out
   episodes with another seed;
2. training (``systems.learning.train_bayesian_policy``: Concrete Dropout, heteroscedastic
   loss, early stopping on validation NLL), checkpointed atomically;
3. held-out imitation RMSE and the coverage of the 95% predictive interval;
4. the learner alone from seeded hanging starts (switch threshold ``inf``: the expert idles);
5. AUROC of the uncertainty (total, epistemic, aleatoric) between nominal-mass runs and the
   window after the cart mass changes;
6. the expert's compute in a hybrid run handing over at a fixed time, against expert-only.

Outputs in ``output_dir``: ``demonstrations.npz``, ``policy.pt``, ``metrics.json``,
``timings.json``, ``report.md``, ``training.png``, ``uncertainty.png`` and the replays
``replay_<name>.html`` (``diagrams.reports.replays``).
"""

import dataclasses
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
from pydrake.common.yaml import yaml_dump_typed
from pydrake.systems.analysis import SimulatorConfig
from tqdm import tqdm

from diagrams.algorithms.statistics import auroc
from diagrams.builders import MakeClosedLoopDiagram
from diagrams.disturbances import parameter_change
from diagrams.hybrid import HybridRollout, MakeHybridRollout
from diagrams.imitation.cloning import (
    ImitationConfig,
    demonstration_stages,
    heldout_metrics,
    training_stage,
)
from diagrams.loop_settings import share_loop_settings
from diagrams.reports.replays import replay_section, write_replays
from diagrams.runtime.cli import experiment_cli
from diagrams.runtime.outputs import save_figure, write_json, write_text
from diagrams.runtime.pool import RolloutSpec
from diagrams.tasks.cartpole import (
    CartPoleTask,
    draw_hanging_start,
    gym_simulator_config,
    is_success,
)
from systems.control.mpc import DdpMpcController, MpcConfig
from systems.plants.cartpole import CartPoleParams
from systems.policy import PolicyConfig
from systems.switch import UNCERTAINTY_NAMES
from systems.validation import (
    check_between,
    check_config_tree,
    check_count,
    check_positive,
    check_window,
)

_LOG = logging.getLogger(__name__)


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
class ImitationJobConfig(ImitationConfig):
    """The imitation checks: the learner's side (``ImitationConfig``'s fields, at the top of the
    tree) and the cart-pole loop it is judged in.

    Attributes:
        output_dir: Where everything is written.
        plant: The true plant's parameters (the demonstrations' and the rollouts'); its
            ``force_limit`` is every box's force bound.
        control_period: The loop's period (s): the expert's and the policy's.
        policy: The policy system (K, sampling); its period and force limit are the loop's.
        mpc: The expert (demonstrations and rollouts); its period and force limit are the
            loop's.
        simulator: Drake's integrator settings (Gym's explicit Euler at 0.02 s).
        evaluation: The checks.
        reuse: Reuse ``demonstrations.npz`` / ``policy.pt`` found in ``output_dir`` when they
            were made with the same config.
        workers: Demonstration processes (the data do not depend on it).
    """

    output_dir: str = "results/imitation"
    plant: CartPoleParams = dataclasses.field(default_factory=CartPoleParams)
    control_period: float = 0.02  # 50 Hz: the paper's 40-60 Hz band, and Gym's tau
    policy: PolicyConfig = dataclasses.field(default_factory=PolicyConfig)
    mpc: MpcConfig = dataclasses.field(default_factory=MpcConfig)
    simulator: SimulatorConfig = dataclasses.field(default_factory=gym_simulator_config)
    evaluation: ImitationEvaluationConfig = dataclasses.field(
        default_factory=ImitationEvaluationConfig
    )
    reuse: bool = True  # a re-run after an interruption skips finished stages
    workers: int = 2  # demonstration processes (the data do not depend on it)

    def validate(self, num_controls: int | None = None) -> None:
        """Writes the loop's period and force limit into the boxes, then raises ValueError
        naming the first bad field."""
        owner = "ImitationJobConfig"
        check_positive(owner, control_period=self.control_period)
        check_config_tree(self, owner)
        share_loop_settings(self, owner, self.loop_fields())
        self.plant.validate()
        super().validate(CartPoleTask.num_controls)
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
        "realtime_factor_median": float(evaluation.duration / np.median(walls)),  # a timing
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
            disturbance=parameter_change("cart_mass", evaluation.disturbance_cart_mass, False).draw(
                disturbance_time, rng
            ),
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


def expert_compute(rollout: HybridRollout, config: "ImitationJobConfig", progress: bool) -> dict:
    """Expert solve time of hybrid runs handing over at ``handover_time`` vs expert-only runs."""
    evaluation = config.evaluation
    rng = np.random.default_rng(evaluation.seed + 2)
    hybrid_ms, expert_ms, hybrid_success, expert_success, handovers = [], [], 0, 0, []
    expert = DdpMpcController(rollout.task.expert_model(), config.mpc)
    expert_loop = MakeClosedLoopDiagram(rollout.task, expert, config.mpc.period)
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
        simulator = expert_loop.create_simulator(start, None, config.simulator)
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


REPLAY_TAG = 4099
"""Seed word of the replays' start (apart from every other draw)."""


def replay_specs(evaluation: ImitationEvaluationConfig) -> list[tuple[str, str, RolloutSpec]]:
    """The replays: one start, the cart-mass change the checks use (the expert told of it),
    with a hand-over at ``t'``, the learner alone, the expert alone."""
    change = parameter_change("cart_mass", evaluation.disturbance_cart_mass, True)
    window = tuple(evaluation.disturbance_time_range)

    def spec(threshold: float, armed: bool = False) -> RolloutSpec:
        seed = (evaluation.seed, REPLAY_TAG)
        return RolloutSpec(threshold, seed, change, window, evaluation.duration, armed)

    return [
        ("handover", "threshold 0: the expert takes over at the cart-mass change", spec(0.0)),
        ("learner_only", "the learner alone (threshold inf)", spec(math.inf)),
        ("expert_only", "the expert alone", spec(0.0, armed=True)),
    ]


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


def run_imitation(config: ImitationJobConfig, progress: bool = True) -> dict:
    """Runs every stage, writes the outputs, returns the metrics."""
    config.validate()
    output = Path(config.output_dir)
    output.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    stage_seconds = {}
    start = time.perf_counter()
    task = CartPoleTask(config.plant)
    demonstrations, heldout = demonstration_stages(
        task, config, (config.mpc, config.simulator), output, config.reuse, progress, config.workers
    )
    stage_seconds["demonstrations"] = time.perf_counter() - start
    start = time.perf_counter()
    model, training = training_stage(
        config, demonstrations, output / "policy.pt", config.reuse, progress
    )
    stage_seconds["training"] = time.perf_counter() - start
    rollout = MakeHybridRollout(
        task,
        model,
        config.policy,
        config.mpc,
        simulator_config=config.simulator,
        terminate_early=False,  # the checks judge the state at T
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
    timings = {
        "stage_seconds": stage_seconds,
        "train_seconds": metrics["training"].pop("train_seconds", None),
        "realtime_factor_median": metrics["learner_alone"].pop("realtime_factor_median"),
        "expert_compute": {
            name: metrics["expert_compute"].pop(name)
            for name in ("hybrid_expert_solve_ms", "expert_only_solve_ms", "ratio")
        },
        "workers": config.workers,
    }
    # Wall-clock figures go to timings.json: metrics.json depends on the config alone.
    write_json(output / "metrics.json", metrics)
    write_json(output / "timings.json", timings)
    write_text(output / "config.yaml", yaml_dump_typed(config))
    _plot_training(training, output / "training.png")
    _plot_uncertainty(example, output / "uncertainty.png")
    replays = write_replays(rollout, replay_specs(config.evaluation), output)
    write_text(output / "report.md", _report(metrics, timings) + "\n" + replay_section(replays))
    return metrics | {"timings": timings}


def _report(metrics: dict, timings: dict) -> str:
    heldout = metrics["heldout"]
    alone = metrics["learner_alone"]
    separation = metrics["uncertainty_separation"]
    compute = metrics["expert_compute"]
    ratio = timings["expert_compute"]["ratio"]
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
| expert solve time, hand-over at {handover} s / expert only | {ratio:.2f} |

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


def loop_picture(config: ImitationJobConfig):
    """The checks' hybrid loop around an untrained network of the configured architecture
    (``--graphviz``)."""
    from systems.learning import BayesianMLP

    config.validate()
    network = BayesianMLP(5, 1, hidden_sizes=tuple(config.network.hidden_sizes)).eval()
    task = CartPoleTask(config.plant)
    return MakeHybridRollout(task, network, config.policy, config.mpc).loop.diagram


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    config, _ = experiment_cli(
        argv,
        "Bayesian imitation of the MPC-DDP expert.",
        ImitationJobConfig,
        "imitation",
        loop_picture,
    )
    metrics = run_imitation(config)
    print(
        f"learner alone {metrics['learner_alone']['successes']}/"
        f"{metrics['learner_alone']['trials']}, coverage {metrics['heldout']['coverage_95']:.3f},"
        f" AUROC total {metrics['uncertainty_separation']['auroc']['total']:.3f}"
    )
    print(f"outputs written to {Path(config.output_dir).resolve()}")


if __name__ == "__main__":
    main()
