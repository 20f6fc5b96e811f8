"""The fully observable cart-pole experiment of the paper, end to end (the main job).

From nothing: expert demonstrations -> Bayesian MLP training -> for each scenario (the cart mass
drops from 1.0 to 0.1, 0.2 or 0.3 at a random time ``t'`` during the swing-up) CEM learns the
switching threshold (Algorithm 2) -> 100 fresh seeded trials compare the learned threshold with
learner only, expert only, a grid of hand-picked thresholds (as DropoutDAgger sweeps) and the
best threshold of a dense sweep.

Writes ``results/cartpole_state/``: ``metrics.json``, ``report.md``, per-scenario figures like the
paper's (reward per CEM episode, threshold per CEM episode, success/failure per sampled
threshold, reward and success against threshold), plus the demonstrations, the policy
checkpoint and one CEM checkpoint per scenario (a re-run resumes from them). Wall-clock
figures go to ``timings.json``, so ``metrics.json`` is identical for any worker count.

Run ``safe-mpc-cartpole-state [--config FILE] [--workers N] [--output DIR]``.
"""

import argparse
import dataclasses
import functools
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed

from diagrams.experiments.imitation import (
    ImitationConfig,
    demonstrations_stage,
    heldout_metrics,
    training_stage,
)
from diagrams.study.cem import (
    CemConfig,
    RolloutPool,
    evaluate_thresholds,
    initial_distribution,
    run_cem,
)
from diagrams.study.outputs import save_figure, write_json, write_text
from systems.learning import load_checkpoint, mc_predict
from systems.perception.novel_object import NovelObjectConfig

_LOG = logging.getLogger(__name__)


@dataclasses.dataclass
class ThresholdEvaluationConfig:
    """The final comparison.

    Attributes:
        trials: Fresh seeded trials per arm and scenario.
        grid: Hand-picked thresholds (variance, N^2), as DropoutDAgger sweeps them.
        sweep_points: Log-spaced thresholds of the dense sweep.
        sweep_trials: Trials per sweep threshold.
        sweep_quantiles: The sweep spans these quantiles of the held-out uncertainty, the
            upper end multiplied by ``sweep_upper_factor``.
        sweep_upper_factor: See ``sweep_quantiles``.
        seed: Seed of the evaluation trials (disjoint from CEM's).
    """

    trials: int = 100  # the 100 fresh trials per arm
    grid: list[float] = dataclasses.field(
        default_factory=lambda: [0.3, 3.0, 30.0]
    )  # round numbers, a decade apart, across the uncertainty's range
    sweep_points: int = 8  # log-spaced: about 2-3 points per decade
    sweep_trials: int = 16  # common to all points; the winner then gets 100 fresh trials
    sweep_quantiles: list[float] = dataclasses.field(default_factory=lambda: [0.05, 1.0])
    sweep_upper_factor: float = 3.0  # reach past the largest nominal uncertainty
    seed: int = 424242


@dataclasses.dataclass
class CartPoleStateConfig:
    """The whole reproduction. Defaults are the main job's embedded config.

    Attributes:
        output_dir: Where everything is written.
        imitation: Demonstrations, held-out data, network, training, policy, expert.
        cart_masses: One scenario per post-disturbance cart mass (kg).
        cem: Algorithm 2's settings.
        evaluation: The final comparison.
        workers: Rollout processes (results do not depend on it).
        expert_knows_disturbance: The expert's model gets the new cart mass at ``t'`` (the
            paper's expert has the simulator's own model); with the nominal model the expert
            cannot recover from a 0.1 kg cart.
    """

    output_dir: str = "results/cartpole_state"
    imitation: ImitationConfig = dataclasses.field(default_factory=ImitationConfig)
    cart_masses: list[float] = dataclasses.field(default_factory=lambda: [0.1, 0.2, 0.3])
    cem: CemConfig = dataclasses.field(default_factory=CemConfig)
    evaluation: ThresholdEvaluationConfig = dataclasses.field(
        default_factory=ThresholdEvaluationConfig
    )
    workers: int = 2  # this machine's cores
    expert_knows_disturbance: bool = True


def load_state_config(path: str | None) -> CartPoleStateConfig:
    """The default config, overridden by the YAML file at ``path`` if given."""
    if path is None:
        return CartPoleStateConfig()
    return yaml_load_typed(
        schema=CartPoleStateConfig, filename=path, defaults=CartPoleStateConfig()
    )


def build_rollout(checkpoint: str, config_yaml: str):
    """Worker-side factory: loads the policy and builds the hybrid diagram (picklable args)."""
    from diagrams.hybrid import HybridRollout

    config = yaml_load_typed(schema=CartPoleStateConfig, data=config_yaml)
    model, _ = load_checkpoint(checkpoint)
    imitation = config.imitation
    return HybridRollout(
        model,
        imitation.policy,
        imitation.mpc,
        plant=imitation.demonstrations.plant,
        simulation=imitation.simulation,
        expert_knows_disturbance=config.expert_knows_disturbance,
    )


def heldout_uncertainty(model, heldout, num_samples: int, seed: int) -> np.ndarray:
    """The learner's total uncertainty on held-out demonstration observations."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        prediction = mc_predict(
            model, torch.as_tensor(heldout.observations, dtype=torch.float32), num_samples
        )
    return prediction.total.numpy()[:, 0]


def _arm(result: dict) -> dict:
    return {
        "threshold": result["threshold"],
        "success_rate": result["success_rate"],
        "learner_share": result["learner_share"],
        "mean_reward": result["mean_reward"],
        "median_handover_delay_s": result["median_handover_delay_s"],
        "handover_fraction": result["handover_fraction"],
    }


def _columns(results: list[dict]) -> dict:
    keys = ("threshold", "success_rate", "learner_share", "mean_reward", "median_handover_delay_s")
    columns = {f"{key}s" if key == "threshold" else key: [r[key] for r in results] for key in keys}
    return columns


def run_scenario(
    pool: RolloutPool,
    config: CartPoleStateConfig,
    cart_mass: float,
    mu0: float,
    sigma0: float,
    sweep_thresholds: np.ndarray,
    output: Path,
    progress: bool,
) -> tuple[dict, dict]:
    """CEM, then the sweep, then every arm on the same fresh trials, for one cart mass.

    Returns ``(timings, scenario)``: wall-clock figures are kept apart so that the scenario's
    metrics are identical for any worker count.
    """
    return learn_and_evaluate_threshold(
        pool,
        config.cem,
        config.evaluation,
        mu0,
        sigma0,
        sweep_thresholds,
        output / f"cem_mass_{cart_mass:g}.json",
        progress,
        label=f"m={cart_mass:g}",
        cart_mass=cart_mass,
        stream=int(round(cart_mass * 1000)),  # independent CEM draws per scenario
    )


def learn_and_evaluate_threshold(
    pool: RolloutPool,
    cem_config: CemConfig,
    evaluation: ThresholdEvaluationConfig,
    mu0: float,
    sigma0: float,
    sweep_thresholds: np.ndarray,
    checkpoint: Path,
    progress: bool,
    label: str,
    cart_mass: float | None = None,
    novel_objects: NovelObjectConfig | None = None,
    outcomes_out: dict | None = None,
    stream: int = 0,
) -> tuple[dict, dict]:
    """One scenario of a threshold experiment (any disturbance): CEM, sweep, arms.

    The disturbance at ``t'`` is a cart-mass change and/or a novel object (see ``run_cem``).
    If ``outcomes_out`` is a dict, each arm's per-rollout outcomes are stored under its name.
    ``stream`` is CEM's random stream (``run_cem``); the sweep and the arms use
    ``evaluation.seed`` in every scenario (the same fresh trials).

    Returns ``(timings, scenario)``.
    """
    start = time.perf_counter()
    cem = run_cem(
        pool,
        cem_config,
        cart_mass,
        mu0,
        sigma0,
        checkpoint,
        progress,
        label,
        novel_objects=novel_objects,
        stream=stream,
    )
    cem_seconds = time.perf_counter() - start
    evaluate = functools.partial(
        evaluate_thresholds,
        pool,
        cart_mass=cart_mass,
        disturbance_time_range=cem_config.disturbance_time_range,
        duration=cem_config.duration,
        novel_objects=novel_objects,
    )
    _LOG.info("%s: sweep over %d thresholds", label, len(sweep_thresholds))
    sweep = evaluate(list(sweep_thresholds), evaluation.sweep_trials, seed=evaluation.seed + 1)
    # The sweep's best: highest mean reward (ties: the larger threshold, more learner).
    best = max(sweep, key=lambda r: (r["mean_reward"], r["threshold"]))
    named = [cem["learned_threshold"], math.inf, 0.0, best["threshold"], *evaluation.grid]
    _LOG.info("%s: evaluating %d arms on %d trials", label, len(named), evaluation.trials)
    # Expert only: threshold 0 armed from t = 0, so the expert drives from the first tick.
    armed = [False, False, True] + [False] * (len(named) - 3)
    outcomes: list = []
    arms = evaluate(
        named,
        evaluation.trials,
        seed=evaluation.seed,
        armed_from_start=armed,
        outcomes_out=outcomes,
    )
    learned, learner_only, expert_only, sweep_best, *grid = arms
    arm_names = ["learned", "learner_only", "expert_only", "sweep_best"] + [
        f"grid_{g['threshold']:g}" for g in grid
    ]
    if outcomes_out is not None:
        for index, name in enumerate(arm_names):
            block = outcomes[index * evaluation.trials : (index + 1) * evaluation.trials]
            outcomes_out[name] = block
    # Where the learned threshold falls against the sweep's success/failure boundary.
    safe = [r["threshold"] for r in sweep if r["success_rate"] >= 0.95]
    unsafe = [r["threshold"] for r in sweep if r["success_rate"] < 0.95]
    boundary = {
        "largest_safe_sweep_threshold": max(safe) if safe else None,
        "smallest_unsafe_sweep_threshold": min(unsafe) if unsafe else None,
        "learned_threshold": cem["learned_threshold"],
    }
    boundary["learned_below_largest_safe"] = (
        safe != [] and cem["learned_threshold"] <= max(safe) * 1.0000001
    )
    grid_at_least_as_safe = [g for g in grid if g["success_rate"] >= learned["success_rate"]]
    timings = {
        "cem_seconds": cem_seconds,
        "mean_expert_solve_ms": {
            name: arm["mean_expert_solve_ms"] for name, arm in zip(arm_names, arms, strict=True)
        },
    }
    return timings, {
        "cart_mass": cart_mass,
        "learned_threshold": cem["learned_threshold"],
        "cem": {
            key: cem[key]
            for key in ("mu0", "sigma0", "mu", "sigma", "converged_episode", "sigma_shrink")
        }
        | {"episodes": cem["episodes"]},
        "arms": {
            "learned": _arm(learned),
            "learner_only": _arm(learner_only),
            "expert_only": _arm(expert_only),
            "grid": _columns(grid) | {"per_threshold": [_arm(g) for g in grid]},
            "sweep_best": _arm(sweep_best),
        },
        "sweep": _columns(sweep),
        "boundary": boundary,
        "learned_share_vs_equally_safe_grid": {
            "grid_thresholds_as_safe": [g["threshold"] for g in grid_at_least_as_safe],
            "learned_share_at_least_theirs": all(
                learned["learner_share"] >= g["learner_share"] - 1e-12
                for g in grid_at_least_as_safe
            ),
        },
    }


def plot_scenario(scenario: dict, path: Path, title: str, unit: str = "N^2") -> None:
    """The paper's four panels for one scenario (Fig. 4 / Fig. 6 layout); ``unit`` is the
    thresholds' (the compared uncertainty's)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episodes = scenario["cem"]["episodes"]
    index = np.arange(1, len(episodes) + 1)
    figure, axes = plt.subplots(2, 2, figsize=(11, 8))
    axes[0, 0].plot(index, [e["total_reward"] for e in episodes], "o-")
    axes[0, 0].set_xlabel("CEM episode")
    axes[0, 0].set_ylabel("total reward of the episode's rollouts")
    axes[0, 0].set_title("(a) total reward per CEM episode")
    mus = np.array([scenario["cem"]["mu0"]] + [e["mu"] for e in episodes])
    sigmas = np.array([scenario["cem"]["sigma0"]] + [e["sigma"] for e in episodes])
    steps = np.arange(0, len(episodes) + 1)
    axes[0, 1].plot(steps, mus, "o-", label="mu")
    axes[0, 1].fill_between(steps, mus - sigmas, mus + sigmas, alpha=0.2, label="mu +- sigma")
    axes[0, 1].set_xlabel("CEM episode (0: data-driven start)")
    axes[0, 1].set_ylabel(f"threshold [{unit}]")
    axes[0, 1].set_title("(b) threshold per CEM episode")
    axes[0, 1].legend()
    for episode in episodes:
        thresholds = np.array(episode["thresholds"])
        successes = np.array(episode["successes"])
        x = np.full(thresholds.size, episode["episode"] + 1)
        axes[1, 0].scatter(x[successes], thresholds[successes], c="tab:green", s=14)
        axes[1, 0].scatter(x[~successes], thresholds[~successes], c="tab:red", marker="x", s=14)
    axes[1, 0].axhline(scenario["learned_threshold"], color="k", ls=":", label="learned")
    axes[1, 0].set_yscale("log")
    axes[1, 0].set_xlabel("CEM episode")
    axes[1, 0].set_ylabel(f"sampled threshold [{unit}]")
    axes[1, 0].set_title("(c) success (green) / failure (red) per sampled threshold")
    axes[1, 0].legend()
    sweep = scenario["sweep"]
    axes[1, 1].semilogx(sweep["thresholds"], sweep["mean_reward"], "o-", label="mean reward")
    axes[1, 1].set_xlabel(f"threshold [{unit}]")
    axes[1, 1].set_ylabel("mean reward")
    twin = axes[1, 1].twinx()
    twin.semilogx(
        sweep["thresholds"], sweep["success_rate"], "s--", c="tab:green", label="success rate"
    )
    twin.set_ylabel("success rate")
    twin.set_ylim(-0.05, 1.05)
    axes[1, 1].axvline(scenario["learned_threshold"], color="k", ls=":", label="learned")
    axes[1, 1].set_title("(d) reward and success against threshold (sweep)")
    axes[1, 1].legend(loc="lower left")
    figure.suptitle(title)
    figure.tight_layout()
    save_figure(figure, path)


def _report(metrics: dict, timings: dict) -> str:
    lines = [
        "# Fully observable cart-pole: learned switching threshold (CEM)",
        "",
        f"Episodes last T = {metrics['episode_duration_s']:g} s; the cart mass changes at t'"
        f" uniform in {metrics['disturbance_time_range_s']} s. Learner alone at nominal mass:"
        f" {metrics['learner_alone_nominal']} succeed by T. Held-out force RMSE"
        f" {metrics['heldout']['rmse']:.2f} N, 95% interval coverage"
        f" {metrics['heldout']['coverage_95']:.3f}. Wall time {timings['wall_seconds']:.0f} s"
        f" with {timings['workers']} workers.",
        "",
        "| cart mass | arm | threshold | success | learner share | mean reward |"
        " hand-over delay (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for mass, scenario in metrics["scenarios"].items():
        arms = scenario["arms"]
        rows = [
            ("learned", arms["learned"]),
            ("learner only", arms["learner_only"]),
            ("expert only", arms["expert_only"]),
            ("sweep best", arms["sweep_best"]),
        ]
        rows += [(f"grid {g['threshold']:g}", g) for g in arms["grid"]["per_threshold"]]
        for name, arm in rows:
            delay = arm["median_handover_delay_s"]
            lines.append(
                f"| {mass} | {name} | {arm['threshold']:.4g} | {arm['success_rate']:.2f} |"
                f" {arm['learner_share']:.3f} | {arm['mean_reward']:.1f} |"
                f" {'-' if delay is None else f'{delay:.2f}'} |"
            )
    lines += [
        "",
        "CEM: sigma shrink and episodes to sigma <= sigma0 / 5; boundary of the sweep.",
        "",
        "| cart mass | mu0 | learned | sigma shrink | converged at episode |"
        " largest safe sweep threshold | smallest unsafe |",
        "|---|---|---|---|---|---|---|",
    ]
    for mass, scenario in metrics["scenarios"].items():
        cem, boundary = scenario["cem"], scenario["boundary"]
        lines.append(
            f"| {mass} | {cem['mu0']:.3g} | {scenario['learned_threshold']:.3g} |"
            f" {cem['sigma_shrink']:.1f}x | {cem['converged_episode']} |"
            f" {boundary['largest_safe_sweep_threshold']} |"
            f" {boundary['smallest_unsafe_sweep_threshold']} |"
        )
    lines += ["", "Figures: `cem_mass_<m>.png` (panels a-d as in the paper's Fig. 4)."]
    return "\n".join(lines) + "\n"


def run_cartpole_state(config: CartPoleStateConfig, progress: bool = True) -> dict:
    """The whole reproduction; writes the outputs and returns the metrics."""
    started = time.perf_counter()
    output = Path(config.output_dir)
    output.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    imitation = config.imitation
    imitation.reuse = True
    demonstrations = demonstrations_stage(
        imitation.demonstrations, output / "demonstrations.npz", True, progress, config.workers
    )
    heldout = demonstrations_stage(
        imitation.heldout, output / "heldout_demonstrations.npz", True, progress, config.workers
    )
    checkpoint = output / "policy.pt"
    model, training = training_stage(imitation, demonstrations, checkpoint, progress)
    held = heldout_metrics(model, heldout, imitation.policy.num_samples, imitation.training_seed)
    uncertainty = heldout_uncertainty(
        model, heldout, imitation.policy.num_samples, imitation.training_seed
    )
    mu0, sigma0 = initial_distribution(uncertainty, config.cem.initial_quantiles)
    low, high = np.quantile(uncertainty, config.evaluation.sweep_quantiles)
    sweep = np.geomspace(
        max(low, 1e-6), high * config.evaluation.sweep_upper_factor, config.evaluation.sweep_points
    )
    factory = functools.partial(build_rollout, str(checkpoint), yaml_dump_typed(config))
    timings: dict = {"workers": config.workers, "training_seconds": training["train_seconds"]}
    metrics: dict = {
        "heldout": held,
        "training": {k: v for k, v in training.items() if k not in ("history", "train_seconds")},
        "initial_distribution": {"mu0": mu0, "sigma0": sigma0},
        "episode_duration_s": config.cem.duration,
        "disturbance_time_range_s": list(config.cem.disturbance_time_range),
        "scenarios": {},
    }
    with RolloutPool(factory, config.workers) as pool:
        nominal = evaluate_thresholds(
            pool,
            [math.inf],
            config.evaluation.trials,
            1.0,
            config.cem.disturbance_time_range,
            config.cem.duration,
            config.evaluation.seed,
        )[0]
        metrics["learner_alone_nominal"] = (
            f"{round(nominal['success_rate'] * nominal['trials'])}/{nominal['trials']}"
        )
        for cart_mass in config.cart_masses:
            timings[f"{cart_mass:g}"], scenario = run_scenario(
                pool, config, cart_mass, mu0, sigma0, sweep, output, progress
            )
            metrics["scenarios"][f"{cart_mass:g}"] = scenario
            plot_scenario(
                scenario,
                output / f"cem_mass_{cart_mass:g}.png",
                f"Fully observable cart-pole, cart mass 1.0 -> {cart_mass:g}",
            )
            write_json(output / "metrics.json", metrics)  # partial results survive a crash
    timings["wall_seconds"] = time.perf_counter() - started
    write_json(output / "metrics.json", metrics)
    write_json(output / "timings.json", timings)
    write_text(output / "config.yaml", yaml_dump_typed(config))
    write_text(output / "report.md", _report(metrics, timings))
    return metrics | {"timings": timings}


def experiment_cli(argv: list[str] | None, description: str, load_config):
    """The threshold experiments' shared command line: ``--config``, ``--output``, ``--workers``,
    ``--quiet``. Returns ``(config, progress)`` with the overrides applied; sets up logging."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--config", help="YAML overriding the default config")
    parser.add_argument("--output", help="output folder (overrides output_dir)")
    parser.add_argument("--workers", type=int, help="rollout processes (default: config)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    config = load_config(args.config)
    if args.output:
        config.output_dir = args.output
    if args.workers:
        config.workers = args.workers
    return config, not args.quiet


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    config, progress = experiment_cli(argv, __doc__.splitlines()[0], load_state_config)
    metrics = run_cartpole_state(config, progress=progress)
    for mass, scenario in metrics["scenarios"].items():
        arms = scenario["arms"]
        print(
            f"cart mass {mass}: learned threshold {scenario['learned_threshold']:.4g},"
            f" success {arms['learned']['success_rate']:.2f},"
            f" learner share {arms['learned']['learner_share']:.3f}"
            f" (learner only {arms['learner_only']['success_rate']:.2f},"
            f" expert only {arms['expert_only']['success_rate']:.2f})"
        )
    print(f"wall time {metrics['timings']['wall_seconds']:.0f} s")
    print(f"outputs written to {Path(config.output_dir).resolve()}")


if __name__ == "__main__":
    main()
