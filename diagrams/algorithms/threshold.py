"""The threshold study every job runs: CEM learns the switch's threshold, then the arms compare.

For one scenario (a disturbance family at ``t'``): CEM (``diagrams.algorithms.cem``) scores
thresholds with Simulator rollouts; a dense sweep of thresholds finds the success/failure boundary
and the best threshold in hindsight; then the learned threshold, learner only, expert only
(threshold 0 armed from t = 0), the sweep's best and a grid of hand-picked thresholds (as
DropoutDAgger sweeps them) run on the same fresh seeded trials (common random numbers).
``plot_scenario`` draws the paper's four panels (the tables are ``diagrams.reports``').
"""

import dataclasses
import functools
import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from diagrams.algorithms.cem import CemConfig, ScoreFunction, initial_distribution, run_cem
from diagrams.algorithms.objectives import Objective, paper_objective
from diagrams.algorithms.records import ArmSummary, CemSummary, ScenarioArm
from diagrams.disturbances import DisturbanceFamily
from diagrams.runtime.outputs import save_figure
from diagrams.runtime.pool import RolloutOutcome, RolloutPool, RolloutSpec
from diagrams.runtime.profile import stage
from systems.validation import check_count, check_non_negative, check_positive, check_window

_LOG = logging.getLogger(__name__)

EVALUATION_TAG = 7919
"""A seed word keeping the evaluation's trials apart from CEM's environments."""


@dataclasses.dataclass
class ThresholdEvaluationConfig:
    """The final comparison.

    Attributes:
        trials: Fresh seeded trials per arm and scenario.
        grid: Hand-picked thresholds (in the switching uncertainty's unit).
        sweep_points: Log-spaced thresholds of the dense sweep.
        sweep_trials: Trials per sweep threshold.
        sweep_quantiles: The sweep spans these quantiles of the held-out uncertainty, the
            upper end multiplied by ``sweep_upper_factor``.
        sweep_upper_factor: See ``sweep_quantiles``.
        seed: Seed of the evaluation trials (disjoint from CEM's).
    """

    trials: int = 100  # 100 fresh trials per arm: a success rate to +-3 points
    grid: list[float] = dataclasses.field(
        default_factory=lambda: [0.3, 3.0, 30.0]
    )  # round numbers, a decade apart, across the uncertainty's range
    sweep_points: int = 8  # log-spaced: about 2-3 points per decade
    sweep_trials: int = 16  # common to all points; the winner then gets 100 fresh trials
    sweep_quantiles: list[float] = dataclasses.field(default_factory=lambda: [0.05, 1.0])
    sweep_upper_factor: float = 3.0  # reach past the largest nominal uncertainty
    seed: int = 424242

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        owner = "ThresholdEvaluationConfig"
        check_count(
            owner,
            trials=self.trials,
            sweep_points=self.sweep_points,
            sweep_trials=self.sweep_trials,
        )
        for index, threshold in enumerate(self.grid):
            check_non_negative(owner, **{f"grid[{index}]": threshold})
        check_window(owner, "sweep_quantiles", self.sweep_quantiles, high=1.0)
        check_positive(owner, sweep_upper_factor=self.sweep_upper_factor)


@dataclasses.dataclass
class Scenario:
    """One disturbance the threshold is learned for.

    Attributes:
        label: Progress and log label (e.g. ``m=0.1``).
        disturbance: What happens at ``t'`` (``None``: nothing changes).
        stream: CEM's random stream (scenarios of one job use different streams).
        checkpoint: CEM's resumable history file.
        description: Plain values put first in the scenario's metrics (e.g. the cart mass).
    """

    label: str
    disturbance: DisturbanceFamily | None
    stream: int
    checkpoint: Path
    description: dict = dataclasses.field(default_factory=dict)


def evaluate_thresholds(
    pool: RolloutPool,
    thresholds: Sequence[float],
    trials: int,
    disturbance: DisturbanceFamily | None,
    disturbance_time_range: Sequence[float],
    duration: float,
    seed: int,
    armed_from_start: Sequence[bool] | None = None,
    desc: str | None = None,
) -> tuple[list[dict], list[RolloutOutcome]]:
    """Each threshold on the same ``trials`` seeded rollouts (common random numbers).

    ``armed_from_start[i]`` arms threshold ``i``'s switch at t = 0 rather than at ``t'``
    (with threshold 0: the expert drives the whole episode); ``desc`` labels a progress bar.

    Returns:
        Per threshold: success rate, mean learner share after ``t'``, mean reward, median
        hand-over delay after ``t'`` (over rollouts that handed over), expert solve time; and
        every rollout's outcome (threshold-major).
    """
    armed = [False] * len(thresholds) if armed_from_start is None else list(armed_from_start)
    specs = [
        RolloutSpec(
            threshold=float(threshold),
            seed_words=(seed, EVALUATION_TAG, trial),
            disturbance=disturbance,
            disturbance_time_range=tuple(disturbance_time_range),
            duration=duration,
            armed_from_start=armed_here,
        )
        for threshold, armed_here in zip(thresholds, armed, strict=True)
        for trial in range(trials)
    ]
    outcomes = pool.map(specs, desc)
    blocks = [outcomes[i * trials : (i + 1) * trials] for i in range(len(thresholds))]
    return [_summarise(t, block) for t, block in zip(thresholds, blocks, strict=True)], outcomes


def _summarise(threshold: float, block: list[RolloutOutcome]) -> dict:
    """The ``ArmSummary`` of one threshold's block, as JSON."""
    delays = [o.handover_delay for o in block if not math.isnan(o.handover_delay)]
    return ArmSummary(
        threshold=float(threshold),
        trials=len(block),
        success_rate=float(np.mean([o.success for o in block])),
        learner_share=float(np.mean([o.learner_share for o in block])),
        mean_reward=float(np.mean([o.reward for o in block])),
        failures=int(sum(not o.success for o in block)),
        handover_fraction=len(delays) / len(block),
        # Learner-to-expert switches from t' on: the expert-only arm, armed from t = 0, takes
        # over at its first decision, before t', and counts none.
        context_switches=float(np.mean([o.handover_delay >= 0.0 for o in block])),
        mean_expert_solves=float(np.mean([o.expert_solves for o in block])),
        median_handover_delay_s=float(np.median(delays)) if delays else None,
        mean_expert_solve_ms=float(np.mean([o.expert_solve_ms for o in block])),
        takeovers_per_episode=float(np.mean([o.takeovers for o in block])),
        handbacks_per_episode=float(np.mean([o.handbacks for o in block])),
    ).to_json()


def success_count(result: dict) -> str:
    """``"k/n"`` of an ``evaluate_thresholds`` row."""
    return f"{round(result['success_rate'] * result['trials'])}/{result['trials']}"


def rollout_score(
    pool: RolloutPool,
    disturbance: DisturbanceFamily | None,
    disturbance_time_range: Sequence[float],
    duration: float,
    objective: Objective = paper_objective,
    armed_from_start: bool = False,
) -> ScoreFunction:
    """CEM's score function: each (threshold, environment) pair as one rollout in ``pool``
    (``armed_from_start``: every switch armed from t = 0 rather than from ``t'``).

    Each outcome's ``reward`` is ``objective``'s value (what CEM ranks); the rollout's own
    reward (Algorithm 2's) is kept as ``paper_reward``.
    """

    def score(thresholds: Sequence[float], environments: Sequence[tuple[int, ...]]) -> list:
        specs = [
            RolloutSpec(
                threshold=float(threshold),
                seed_words=tuple(environment),
                disturbance=disturbance,
                disturbance_time_range=tuple(disturbance_time_range),
                duration=duration,
                armed_from_start=armed_from_start,
            )
            for threshold in thresholds
            for environment in environments
        ]
        outcomes = [outcome.to_dict() for outcome in pool.map(specs)]
        for outcome in outcomes:
            outcome["paper_reward"] = outcome["reward"]
            outcome["reward"] = objective(outcome)
        return outcomes

    return score


def start_and_sweep(
    uncertainty: np.ndarray, cem: CemConfig, evaluation: ThresholdEvaluationConfig
) -> tuple[float, float, np.ndarray]:
    """The data-driven CEM start ``(mu0, sigma0)`` and the sweep's log-spaced thresholds, from
    the learner's switching uncertainty on held-out demonstrations."""
    mu0, sigma0 = initial_distribution(uncertainty, cem.initial_quantiles)
    low, high = np.quantile(uncertainty, evaluation.sweep_quantiles)
    sweep = np.geomspace(
        max(low, 1e-6), high * evaluation.sweep_upper_factor, evaluation.sweep_points
    )
    return mu0, sigma0, sweep


ARM_KEYS = tuple(field.name for field in dataclasses.fields(ScenarioArm))
"""The figures of a scenario's arm (``ScenarioArm``'s fields)."""


def _arm(result: dict) -> dict:
    return ScenarioArm.of(ArmSummary.from_json(result)).to_json()


def _columns(results: list[dict]) -> dict:
    keys = ARM_KEYS[:5]
    return {f"{key}s" if key == "threshold" else key: [r[key] for r in results] for key in keys}


def study_scenario(
    pool: RolloutPool,
    cem_config: CemConfig,
    evaluation: ThresholdEvaluationConfig,
    start: tuple[float, float],
    sweep_thresholds: np.ndarray,
    scenario: Scenario,
    progress: bool,
) -> tuple[dict, dict, dict[str, list[RolloutOutcome]]]:
    """CEM, then the sweep, then every arm on the same fresh trials, for one scenario.

    The sweep and the arms use ``evaluation.seed`` in every scenario (the same fresh trials).

    Returns:
        ``(timings, metrics, outcomes)``: wall-clock figures apart, so that the scenario's
        metrics are identical for any worker count; each arm's rollouts by arm name.
    """
    began = time.perf_counter()
    window, duration = cem_config.disturbance_time_range, cem_config.duration
    with stage("cem"):
        cem = run_cem(
            rollout_score(pool, scenario.disturbance, window, duration),
            cem_config,
            *start,
            checkpoint=scenario.checkpoint,
            progress=progress,
            label=scenario.label,
            stream=scenario.stream,
            depends_on={"disturbance": _settings(scenario.disturbance), "window": list(window)},
        )
    cem_seconds = time.perf_counter() - began
    evaluate = functools.partial(
        evaluate_thresholds,
        pool,
        disturbance=scenario.disturbance,
        disturbance_time_range=window,
        duration=duration,
    )
    _LOG.info("%s: sweep over %d thresholds", scenario.label, len(sweep_thresholds))
    label = (lambda name: f"{scenario.label} {name}") if progress else (lambda name: None)
    with stage("sweep"):
        sweep, _ = evaluate(
            list(sweep_thresholds),
            evaluation.sweep_trials,
            seed=evaluation.seed + 1,
            desc=label("sweep"),
        )
    with stage("arms"):
        arms, outcomes = _run_arms(
            functools.partial(evaluate, desc=label("arms")),
            evaluation,
            cem["learned_threshold"],
            sweep,
        )
    timings = {
        "cem_seconds": cem_seconds,
        "mean_expert_solve_ms": {name: arm["mean_expert_solve_ms"] for name, arm in arms.items()},
    }
    metrics = scenario.description | _scenario_metrics(cem, arms, sweep)
    return timings, metrics, outcomes


def _settings(disturbance: DisturbanceFamily | None):
    return None if disturbance is None else dataclasses.asdict(disturbance)


def _run_arms(evaluate, evaluation: ThresholdEvaluationConfig, learned: float, sweep: list):
    """Every arm on the evaluation's trials; ``(arms by name, outcomes by name)``."""
    # The sweep's best: highest mean reward (ties: the larger threshold, more learner).
    best = max(sweep, key=lambda r: (r["mean_reward"], r["threshold"]))
    named = [learned, math.inf, 0.0, best["threshold"], *evaluation.grid]
    names = ["learned", "learner_only", "expert_only", "sweep_best"]
    names += [f"grid_{g:g}" for g in evaluation.grid]
    _LOG.info("evaluating %d arms on %d trials", len(named), evaluation.trials)
    # Expert only: threshold 0 armed from t = 0, so the expert drives from the first tick.
    armed = [False, False, True] + [False] * (len(named) - 3)
    results, outcomes = evaluate(
        named, evaluation.trials, seed=evaluation.seed, armed_from_start=armed
    )
    trials = evaluation.trials
    blocks = [outcomes[i * trials : (i + 1) * trials] for i in range(len(named))]
    return dict(zip(names, results, strict=True)), dict(zip(names, blocks, strict=True))


def _scenario_metrics(cem: dict, arms: dict, sweep: list) -> dict:
    learned = arms["learned"]
    grid = [arm for name, arm in arms.items() if name.startswith("grid_")]
    # Where the learned threshold falls against the sweep's success/failure boundary.
    safe = [r["threshold"] for r in sweep if r["success_rate"] >= 0.95]
    unsafe = [r["threshold"] for r in sweep if r["success_rate"] < 0.95]
    boundary = {
        "largest_safe_sweep_threshold": max(safe) if safe else None,
        "smallest_unsafe_sweep_threshold": min(unsafe) if unsafe else None,
        "learned_threshold": cem["learned_threshold"],
        "learned_below_largest_safe": (
            safe != [] and cem["learned_threshold"] <= max(safe) * 1.0000001
        ),
    }
    as_safe = [g for g in grid if g["success_rate"] >= learned["success_rate"]]
    return {
        "learned_threshold": cem["learned_threshold"],
        "cem": CemSummary.from_json(cem).to_json(),
        "arms": {
            "learned": _arm(learned),
            "learner_only": _arm(arms["learner_only"]),
            "expert_only": _arm(arms["expert_only"]),
            "grid": _columns(grid) | {"per_threshold": [_arm(g) for g in grid]},
            "sweep_best": _arm(arms["sweep_best"]),
        },
        "sweep": _columns(sweep),
        "boundary": boundary,
        "learned_share_vs_equally_safe_grid": {
            "grid_thresholds_as_safe": [g["threshold"] for g in as_safe],
            "learned_share_at_least_theirs": all(
                learned["learner_share"] >= g["learner_share"] - 1e-12 for g in as_safe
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
