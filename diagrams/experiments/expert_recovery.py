"""Does the safety net hold? The MPC-DDP expert alone after a plant change at a random time.

For each case (a set of plant parameters that change at ``t'``), each expert of the config runs
the same seeded trials: a hanging start, ``t'`` uniform over the episode, the task's success
test at ``T``. The experts differ in what their model knows (``diagrams.expert_models``): the
default runs the told expert (the paper's setting), the adaptive one that nobody tells but that
identifies the plant online, and the one that is neither told nor adaptive, on a cart-mass
sweep (0.05-1.0 kg) and changes of the pole mass, pole length and gravity, then a family
where the expert takes over from a trained learner in the middle of its swing-up, cold, as the
plant changes (``HandoverConfig``). For an adaptive expert each case also reports how long its
estimate took to settle within 5% of the truth.

Writes ``metrics.json`` (successes per case and expert, with a Clopper-Pearson lower bound,
identification times and every failure; deterministic), ``timings.json`` (tick wall times:
median, p90, p99, max), ``recovery.png`` (success per case), ``recovery_trial.png`` (one
trial an expert fails and the first succeeds: theta, force and iterations per tick for
each), ``config.yaml``, ``report.md`` and the hand-over learner's ``demonstrations.npz`` and
``policy.pt`` (reused when unchanged).

Run ``safe-mpc-expert-recovery [--config_name tiny] [--config_text YAML] [--workers W]``.
"""

import dataclasses
import functools
import logging
import time
from pathlib import Path

import numpy as np
import torch
from pydrake.common.yaml import yaml_dump_typed
from tqdm import tqdm

from diagrams.algorithms.expert_trials import (
    ExpertOutcome,
    ExpertWorker,
    HandoverWorker,
    make_expert_rollout,
    make_handover_rollout,
)
from diagrams.algorithms.statistics import clopper_pearson_lower
from diagrams.disturbances import ParameterChangeFamily
from diagrams.expert_models import ExpertConfig, IdentifiedModel, NominalModel, is_told
from diagrams.imitation.cloning import ImitationConfig, demonstrations_stage, training_stage
from diagrams.loop_settings import share_loop_settings
from diagrams.reports.recovery_report import (
    find_example,
    plot_recovery,
    plot_trial,
    recovery_report,
)
from diagrams.reports.replays import replay_section, write_replays
from diagrams.runtime.cli import run_job
from diagrams.runtime.outputs import write_job_outputs
from diagrams.runtime.pool import RolloutPool, RolloutSpec
from diagrams.tasks.cartpole import CartPoleTask
from systems.control.mpc import MpcConfig
from systems.plants.cartpole import PARAMETER_NAMES, CartPoleParams
from systems.policy import PolicyConfig
from systems.validation import check_config_tree, check_positive

_LOG = logging.getLogger(__name__)


def _default_cases() -> list[dict[str, float]]:
    cart_masses = [0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.7, 1.0]  # 1.0: the nominal mass
    others = [
        {"pole_mass": 0.05},  # half the pole
        {"pole_mass": 0.3},  # three times the pole
        {"pole_half_length": 0.3},  # a 40% shorter pole: faster dynamics
        {"pole_half_length": 0.8},  # a 60% longer pole
        {"gravity": 7.35},  # 25% less gravity
        {"gravity": 12.25},  # 25% more gravity
    ]
    return [{"cart_mass": mass} for mass in cart_masses] + others


@dataclasses.dataclass
class HandoverConfig:
    """The family where the expert takes over in the middle of the learner's swing-up.

    A learner trained on the expert's demonstrations (``learner``) drives from the hanging
    start; at ``t'``, uniform in ``time_range`` (while it swings the pole up), the plant
    changes (each of ``cases``) and the expert takes over from the learner's state with no
    plan of its own (it idled while the learner drove): a start the recovery from ``t = 0``
    never sees.

    Attributes:
        cases: Each a set of plant parameters set at the hand-over (none: no such family).
        time_range: The hand-over time's window (s).
        learner: The learner's demonstrations and training (reused when unchanged).
        policy: The learner's settings in the loop (``period`` and ``force_limit`` are the
            study's).
    """

    cases: list[dict[str, float]] = dataclasses.field(
        default_factory=lambda: [{"cart_mass": 0.1}, {"pole_half_length": 0.3}]
    )  # the lightest of the paper's carts, the fastest pole
    time_range: list[float] = dataclasses.field(default_factory=lambda: [0.3, 1.2])
    learner: ImitationConfig = dataclasses.field(default_factory=ImitationConfig)
    policy: PolicyConfig = dataclasses.field(default_factory=PolicyConfig)


@dataclasses.dataclass
class ExpertRecoveryConfig:
    """The expert-alone recovery study.

    Attributes:
        output_dir: Where the outputs go (created).
        plant: The true plant's nominal parameters (the expert's model starts from them).
        control_period: The loop's period (s): every expert's (their ``mpc.period`` is set
            from it; their ``mpc.force_limit`` from the plant's).
        experts: Name -> expert (its settings and what its model knows); every expert runs
            every trial.
        cases: Each a set of plant parameters (names of ``CartPoleParams``) set at ``t'``.
        trials: Seeded trials per case.
        duration: ``T`` (s).
        disturbance_time_range: ``t'`` is uniform in this window (s).
        required_successes: The pass mark per case (reported, not enforced).
        handover: The mid-swing-up hand-over family (its cases run after ``cases``).
        seed: Seed of every draw.
        workers: Rollout processes.
    """

    output_dir: str = "results/expert_recovery"  # everything this run writes goes here
    plant: CartPoleParams = dataclasses.field(default_factory=CartPoleParams)
    control_period: float = 0.02  # 50 Hz: the paper's 40-60 Hz band, and Gym's tau
    experts: dict[str, ExpertConfig] = dataclasses.field(
        default_factory=lambda: {
            "told": ExpertConfig(),
            "adaptive": ExpertConfig(model=IdentifiedModel()),
            "not_told": ExpertConfig(model=NominalModel()),
        }
    )  # what a deployed expert can count on, between the paper's setting and nothing
    cases: list[dict[str, float]] = dataclasses.field(default_factory=_default_cases)
    trials: int = 200  # a 95% lower bound of 0.985 when all succeed
    duration: float = 4.0  # the threshold studies' T
    disturbance_time_range: list[float] = dataclasses.field(
        default_factory=lambda: [0.0, 4.0]
    )  # any time in the episode: mid swing-up, mid balance
    required_successes: int = 199  # at most one failure in 200
    handover: HandoverConfig = dataclasses.field(default_factory=HandoverConfig)
    seed: int = 0
    workers: int = 2  # the machine's two cores

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        if not self.experts:
            raise ValueError("ExpertRecoveryConfig.experts must name at least one expert")
        owner = "ExpertRecoveryConfig"
        check_positive(owner, control_period=self.control_period, duration=self.duration)
        check_config_tree(self, owner)
        share_loop_settings(
            self,
            "ExpertRecoveryConfig",
            {
                "control_period": [f"experts.{name}.mpc.period" for name in self.experts]
                + ["handover.policy.period"],
                "plant.force_limit": [f"experts.{name}.mpc.force_limit" for name in self.experts]
                + ["handover.policy.force_limit"],
            },
        )
        for name, expert in self.experts.items():
            try:
                expert.validate()
            except ValueError as error:
                raise ValueError(f"ExpertRecoveryConfig.experts[{name!r}]: {error}") from None
        self.plant.validate()
        for field, cases in (("cases", self.cases), ("handover.cases", self.handover.cases)):
            for index, case in enumerate(cases):
                unknown = set(case) - set(PARAMETER_NAMES)
                if not case or unknown:
                    raise ValueError(
                        f"ExpertRecoveryConfig.{field}[{index}] must set parameters of "
                        f"{list(PARAMETER_NAMES)}, got {case}"
                    )
                CartPoleParams(**(dataclasses.asdict(self.plant) | case)).validate()
        self.handover.learner.validate(num_controls=1)
        if self.trials < 1 or not 0 <= self.required_successes <= self.trials:
            raise ValueError(
                "ExpertRecoveryConfig.trials must be >= 1 and required_successes <= it"
            )
        for field in ("disturbance_time_range", "handover.time_range"):
            low, high = (
                self.disturbance_time_range if "." not in field else self.handover.time_range
            )
            if not 0 <= low <= high <= self.duration:
                raise ValueError(
                    f"ExpertRecoveryConfig.{field} must lie in [0, duration], got {[low, high]}"
                )


def case_label(case: dict[str, float]) -> str:
    """``cart_mass 0.2`` (several parameters joined by ``, ``)."""
    return ", ".join(f"{name} {value:g}" for name, value in case.items())


def _specs(config: ExpertRecoveryConfig, index: int, case: dict, told: bool) -> list[RolloutSpec]:
    """The case's seeded trials (the same for every expert; ``told``: the change sets the
    expert's model too)."""
    family = ParameterChangeFamily(tuple(case.items()), told)
    return [
        RolloutSpec(
            threshold=0.0,  # unused: no switch
            seed_words=(config.seed, index, trial),
            disturbance=family,
            disturbance_time_range=tuple(config.disturbance_time_range),
            duration=config.duration,
        )
        for trial in range(config.trials)
    ]


def _case_metrics(config, label: str, case: dict, outcomes: list[ExpertOutcome]) -> dict:
    successes = sum(outcome.success for outcome in outcomes)
    return {
        "case": label,
        "values": case,
        "trials": len(outcomes),
        "successes": successes,
        "success_rate": successes / len(outcomes),
        "success_lower_95": clopper_pearson_lower(successes, len(outcomes)),
        "passes": successes >= config.required_successes,
        "restarts": sum(outcome.restarts for outcome in outcomes),
        "mean_iterations": float(np.mean([outcome.mean_iterations for outcome in outcomes])),
        "max_iterations": max(outcome.max_iterations for outcome in outcomes),
        **_identification(outcomes),
        "failures": [
            {"trial": trial} | outcome.to_dict()
            for trial, outcome in enumerate(outcomes)
            if not outcome.success
        ],
    }


def _identification(outcomes: list[ExpertOutcome]) -> dict:
    """``identification``: trials whose estimate settled within 5% of the truth by ``T``, and
    the median and 95th percentile of the time it took (s, over those); empty for an expert
    that identifies nothing."""
    times = [o.identification_time for o in outcomes if o.identification_time is not None]
    if not times:
        return {}
    settled = np.array([t for t in times if np.isfinite(t)])
    return {
        "identification": {
            "settled": int(settled.size),
            "median_s": float(np.median(settled)) if settled.size else None,
            "p95_s": float(np.percentile(settled, 95)) if settled.size else None,
        }
    }


def _tick_timings(outcomes: list[ExpertOutcome]) -> dict:
    ticks = np.concatenate([np.asarray(outcome.tick_ms) for outcome in outcomes])
    return {
        "ticks": int(ticks.size),
        "median_ms": float(np.median(ticks)),
        "p90_ms": float(np.percentile(ticks, 90)),
        "p99_ms": float(np.percentile(ticks, 99)),
        "max_ms": float(ticks.max()),
        "time_cap_hits": sum(outcome.time_cap_hits for outcome in outcomes),
    }


def _run_expert(config, name: str, task, progress: bool) -> list[list[ExpertOutcome]]:
    """Every case's trials under expert ``name``."""
    expert = config.experts[name]
    factory = functools.partial(make_expert_rollout, task, expert)
    per_case = []
    with RolloutPool(factory, config.workers, worker=ExpertWorker) as pool:
        for index, case in enumerate(
            tqdm(config.cases, desc=f"{name}: cases", disable=not progress)
        ):
            per_case.append(pool.map(_specs(config, index, case, is_told(expert.model))))
    return per_case


HANDOVER_STREAM = 7_919
"""The hand-over trials' seed word (after the study's seed): their own draws."""


def labelled_cases(config: ExpertRecoveryConfig) -> list[tuple[str, dict]]:
    """Every case of the study as ``(label, values)``: ``cases``, then the hand-over family's."""
    return [(case_label(case), case) for case in config.cases] + [
        (f"hand-over mid swing-up: {case_label(case)}", case) for case in config.handover.cases
    ]


def _handover_learner(config: ExpertRecoveryConfig, task, output: Path, progress: bool) -> str:
    """The hand-over family's learner, trained (or reused) in ``output``; its checkpoint."""
    learner = config.handover.learner
    mpc = MpcConfig(period=config.control_period, force_limit=config.plant.force_limit)
    loop = (mpc, task.simulator_config())
    path = output / "demonstrations.npz"
    demonstrations = demonstrations_stage(
        task, learner.demonstrations, loop, path, True, progress, config.workers
    )
    training_stage(learner, demonstrations, output / "policy.pt", True, progress)
    return str(output / "policy.pt")


def _run_handover(config, name: str, task, checkpoint: str, progress: bool) -> list:
    """The hand-over family's trials under expert ``name``, per case."""
    expert, handover = config.experts[name], config.handover
    factory = functools.partial(make_handover_rollout, task, expert, checkpoint, handover.policy)
    per_case = []
    with RolloutPool(factory, config.workers, worker=HandoverWorker) as pool:
        for index, case in enumerate(
            tqdm(handover.cases, desc=f"{name}: hand-overs", disable=not progress)
        ):
            family = ParameterChangeFamily(tuple(case.items()), is_told(expert.model))
            specs = [
                RolloutSpec(
                    threshold=0.0,  # hands over at the first tick of t'
                    seed_words=(config.seed, HANDOVER_STREAM, index, trial),
                    disturbance=family,
                    disturbance_time_range=tuple(handover.time_range),
                    duration=config.duration,
                )
                for trial in range(config.trials)
            ]
            per_case.append(pool.map(specs))
    return per_case


def _example_trial(config, task, outcomes: dict, output: Path) -> dict | None:
    """``recovery_trial.png`` and ``replay_<expert>.html`` of the first trial an expert fails
    and the first one does not (replays only, of the first trial, if there is none);
    ``(its metrics or None, the replays)``."""
    found = find_example({name: runs[: len(config.cases)] for name, runs in outcomes.items()})
    case_index, trial = (0, 0) if found is None else found  # no such trial: replay the first
    case = config.cases[case_index]
    specs = {
        name: _specs(config, case_index, case, is_told(expert.model))[trial]
        for name, expert in config.experts.items()
    }
    title = f"{case_label(case)}, trial {trial}"
    replays = []
    for name, expert in config.experts.items():  # the same trial under each expert
        chosen = [(name, f"the expert {name!r}, {title}", specs[name])]
        replays += write_replays(make_expert_rollout(task, expert), chosen, output)
    if found is None:
        return None, replays
    success = plot_trial(config.experts, task, specs, title, output / "recovery_trial.png")
    return {"case": case_label(case), "trial": trial, "success": success}, replays


def run_expert_recovery(config: ExpertRecoveryConfig, progress: bool = True) -> dict:
    """Runs the study and writes its outputs; returns the metrics (with the timings)."""
    config.validate()
    started = time.perf_counter()
    output = Path(config.output_dir)
    output.mkdir(parents=True, exist_ok=True)
    task = CartPoleTask(config.plant)
    torch.set_num_threads(1)  # the rollouts' policy; training sets its own threads
    learner = _handover_learner(config, task, output, progress) if config.handover.cases else None
    metrics: dict = {"trials_per_case": config.trials, "experts": {}}
    timings: dict = {"workers": config.workers, "experts": {}}
    outcomes = {}
    for name in config.experts:
        outcomes[name] = _run_expert(config, name, task, progress)
        if learner is not None:
            outcomes[name] += _run_handover(config, name, task, learner, progress)
        cases = [
            _case_metrics(config, label, case, result)
            for (label, case), result in zip(labelled_cases(config), outcomes[name], strict=True)
        ]
        metrics["experts"][name] = {
            "cases": cases,
            "cases_passed": sum(case["passes"] for case in cases),
            "worst_success_rate": min(case["success_rate"] for case in cases),
        }
        timings["experts"][name] = _tick_timings([o for result in outcomes[name] for o in result])
    plot_recovery(metrics, output / "recovery.png")
    metrics["example_trial"], replays = _example_trial(config, task, outcomes, output)
    timings["wall_seconds"] = time.perf_counter() - started
    return write_job_outputs(
        output,
        metrics,
        timings,
        yaml_dump_typed(config),
        recovery_report(config, metrics, timings) + "\n" + replay_section(replays),
    )


def _summary(metrics: dict) -> list[str]:
    return [
        f"{name}: {expert['cases_passed']}/{len(expert['cases'])} cases pass,"
        f" worst success {expert['worst_success_rate']:.3f}"
        for name, expert in metrics["experts"].items()
    ]


def loop_picture(config: ExpertRecoveryConfig):
    """The first expert's closed loop ``Diagram`` (``--graphviz``)."""
    config.validate()
    task = CartPoleTask(config.plant)
    return make_expert_rollout(task, next(iter(config.experts.values()))).loop.diagram


def main(argv: list[str] | None = None) -> None:
    """``safe-mpc-expert-recovery``: the expert-alone recovery study."""
    run_job(
        argv,
        "The MPC-DDP expert alone after a plant change: told, adaptive and not told.",
        ExpertRecoveryConfig,
        "expert_recovery",
        run_expert_recovery,
        _summary,
        loop_picture,
    )


if __name__ == "__main__":
    main()
