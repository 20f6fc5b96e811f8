"""The fully observable cart-pole experiment of the paper, end to end (the main job).

From nothing: expert demonstrations -> Bayesian MLP training -> for each scenario (the cart mass
drops from 1.0 to 0.1, 0.2 or 0.3 at a random time ``t'`` during the swing-up) CEM learns the
switching threshold (Algorithm 2) -> fresh seeded trials (25 per arm; 100 with ``--config_name
full``) compare the learned threshold with learner only, expert only, a grid of hand-picked
thresholds (as DropoutDAgger sweeps) and the best threshold of a dense sweep.

Writes ``results/cartpole_state/``: ``metrics.json``, ``report.md``, per-scenario figures like
the paper's (reward per CEM episode, threshold per CEM episode, success/failure per sampled
threshold, reward and success against threshold), plus the demonstrations, the policy
checkpoint and one CEM checkpoint per scenario (a re-run resumes from them). Wall-clock
figures go to ``timings.json``, so ``metrics.json`` is identical for any worker count.

Run ``safe-mpc-cartpole-state [--config FILE] [--config_text YAML] [--workers N] [--output DIR]``.
"""

import copy
import dataclasses
import functools
import math
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.systems.analysis import SimulatorConfig

from diagrams.algorithms.cem import CemConfig, initial_distribution
from diagrams.algorithms.certification import CertificationConfig
from diagrams.algorithms.deployable import run_deployable_stage
from diagrams.algorithms.deployable_config import DeployableConfig, SwitchingRulesConfig
from diagrams.algorithms.loops import loop_boxes, point_risks
from diagrams.algorithms.rules import LOOPS
from diagrams.algorithms.threshold import (
    Scenario,
    ThresholdEvaluationConfig,
    evaluate_thresholds,
    plot_scenario,
    start_and_sweep,
    study_scenario,
    success_count,
)
from diagrams.disturbances import parameter_change
from diagrams.expert_models import is_told
from diagrams.hybrid import MakeHybridRollout
from diagrams.imitation.cloning import (
    ImitationConfig,
    demonstration_stages,
    heldout_metrics,
    training_stage,
)
from diagrams.loop_settings import share_loop_settings
from diagrams.reports.deployable_report import plot_deployable
from diagrams.reports.replays import replay_section, representative_specs, write_replays
from diagrams.reports.results_tables import state_section
from diagrams.reports.seed_spread import seed_spread, spread_lines
from diagrams.runtime.cli import arms_summary, run_job
from diagrams.runtime.outputs import write_job_outputs, write_json
from diagrams.runtime.pool import RolloutPool
from diagrams.tasks.cartpole import CartPoleTask, gym_simulator_config
from systems.atomic import remove_stale_temporaries
from systems.control.mpc import MpcConfig
from systems.learning import load_checkpoint, mc_predict
from systems.plants.cartpole import CartPoleParams
from systems.policy import PolicyConfig
from systems.switch import SwitchConfig
from systems.validation import check_config_tree, check_positive


def _main_job_imitation() -> ImitationConfig:
    """The imitation stages of the main job: 90 training epochs (``full``: 250)."""
    imitation = ImitationConfig()
    imitation.training.max_epochs = 90
    return imitation


def _main_job_deployable() -> DeployableConfig:
    """The deployable study of the main job, sized for its 15 minutes beside the paper's: 16
    trials per family and arm on the paper study's trial seeds, 150 + 150 calibration trials
    (the fewest that can certify a 2 % risk at delta 0.05) on the learned threshold, 2
    environments per CEM episode, 30 learner-alone episodes for the learned peers'
    classifiers (``full`` sizes them up; ``deployable_full`` runs the safety arms on 200)."""
    return DeployableConfig(
        trials=16,
        seed=ThresholdEvaluationConfig.seed,
        environments_per_episode=2,
        certification=CertificationConfig(
            trials=150, confirmation_trials=150, ladder_factors=[1.0]
        ),
        detection_trials=10,
        rules=SwitchingRulesConfig(conformal_episodes=20, risk_episodes=30),
    )


@dataclasses.dataclass
class CartPoleStateConfig:
    """The whole reproduction. Defaults are the main job's embedded config, sized to run from
    nothing in about 15 minutes on two cores; the named config ``full`` (in
    ``diagrams/scenarios/cartpole_state.yaml``) has the full-size studies.

    Attributes:
        output_dir: Where everything is written.
        plant: The true plant's parameters (the demonstrations' and the rollouts'); its
            ``force_limit`` is every box's force bound.
        control_period: The loop's period (s): the expert's, the policy's and the switch's.
        policy: The policy system (K, sampling); its period and force limit are the loop's.
        mpc: The expert (demonstrations and rollouts); its period and force limit are the
            loop's.
        simulator: Drake's integrator settings (Gym's explicit Euler at 0.02 s).
        imitation: Demonstrations, held-out data, network and training.
        switch: The switch's settings (its threshold and arming time are set per rollout;
            its period and force limit are the loop's).
        cart_masses: One scenario per post-disturbance cart mass (kg).
        cem: Algorithm 2's settings.
        evaluation: The final comparison.
        deployable: One switch learned over a mixture of disturbances, certified, and
            compared with the peers' rules (``diagrams.algorithms.deployable``).
        training_seeds: Runs of the pipeline, with training seeds
            ``imitation.training_seed + k``; the first writes to ``output_dir``, the others to
            ``output_dir/seeds/<seed>/``, and the spread of every arm goes to ``metrics.json``.
        workers: Rollout processes (results do not depend on it).
        expert_knows_disturbance: The paper reproduction's expert gets the new cart mass at
            ``t'`` (the paper's expert has the simulator's own model); with the nominal model
            it cannot recover from a 0.1 kg cart. The deployable study's expert is its own
            (``deployable.expert_model``: identified online by default).
        replays: Write ``replay_<name>.html`` (``diagrams.reports.replays``) for three of the
            last cart mass's evaluation trials.
    """

    output_dir: str = "results/cartpole_state"
    plant: CartPoleParams = dataclasses.field(default_factory=CartPoleParams)
    control_period: float = 0.02  # 50 Hz: the paper's 40-60 Hz band, and Gym's tau
    policy: PolicyConfig = dataclasses.field(default_factory=PolicyConfig)
    mpc: MpcConfig = dataclasses.field(default_factory=MpcConfig)
    simulator: SimulatorConfig = dataclasses.field(default_factory=gym_simulator_config)
    imitation: ImitationConfig = dataclasses.field(default_factory=_main_job_imitation)
    switch: SwitchConfig = dataclasses.field(default_factory=SwitchConfig)
    cart_masses: list[float] = dataclasses.field(default_factory=lambda: [0.1, 0.2, 0.3])
    cem: CemConfig = dataclasses.field(
        default_factory=lambda: CemConfig(environments_per_episode=2)
    )
    evaluation: ThresholdEvaluationConfig = dataclasses.field(
        default_factory=lambda: ThresholdEvaluationConfig(trials=25, sweep_points=4, sweep_trials=8)
    )
    deployable: DeployableConfig = dataclasses.field(default_factory=_main_job_deployable)
    training_seeds: int = 1  # one training run; 3 measure each arm's spread
    workers: int = 2  # this machine's cores
    expert_knows_disturbance: bool = True  # the paper's expert has the simulator's model
    replays: bool = True  # Meshcat replays of a hand-over, the learner alone, the expert alone

    def validate(self) -> None:
        """Writes the loop's period and force limit into the boxes, then raises ValueError
        naming the bad field."""
        check_positive("CartPoleStateConfig", control_period=self.control_period)
        check_config_tree(self, "CartPoleStateConfig")
        share_loop_settings(
            self,
            "CartPoleStateConfig",
            {
                "control_period": ["mpc.period", "policy.period", "switch.period"],
                "plant.force_limit": [
                    "mpc.force_limit",
                    "policy.force_limit",
                    "switch.force_limit",
                ],
            },
        )
        self.plant.validate()
        self.imitation.validate(CartPoleTask.num_controls)
        self.mpc.validate()
        self.policy.validate()
        self.switch.validate()
        self.cem.validate()
        self.evaluation.validate()
        if self.training_seeds < 1:
            raise ValueError(
                f"CartPoleStateConfig.training_seeds must be >= 1, got {self.training_seeds}"
            )
        if self.deployable.enabled:
            self.deployable.validate(CartPoleTask.parameter_names)
            if not self.cart_masses:
                raise ValueError(
                    "CartPoleStateConfig.cart_masses must not be empty when the deployable "
                    "study runs (its per-scenario CEM arm reads them)"
                )


def build_rollout(
    checkpoint: str, config_yaml: str, loop: str = "policy", deployable: bool = False
):
    """Worker-side factory: loads the policy and builds the hybrid diagram (picklable args);
    ``loop`` names the switch's loop (``diagrams.algorithms.loops``: the paper's ``policy``, or
    a deployable study's); ``deployable`` gives it the deployable study's expert
    (``expert_model``)."""
    config = yaml_load_typed(schema=CartPoleStateConfig, data=config_yaml)
    model, _ = load_checkpoint(checkpoint)
    return assemble_rollout(config, model, loop, deployable)


def assemble_rollout(
    config: CartPoleStateConfig, model, loop: str = "policy", deployable: bool = False
):
    """The job's hybrid loop around ``model`` (``build_rollout`` without the checkpoint): the
    paper's told expert, or with ``deployable`` the deployable study's."""
    task = CartPoleTask(config.plant)
    signal, switch = loop_boxes(
        task,
        config.deployable,
        loop,
        model,
        config.switch,
        config.control_period,
        Path(config.output_dir),
    )
    return MakeHybridRollout(
        task,
        model,
        config.policy,
        config.mpc,
        switch,
        expert_model=config.deployable.expert_model if deployable else None,
        simulator_config=config.simulator,
        signal=signal,
    )


def loop_picture(config: CartPoleStateConfig):
    """The hybrid loop's ``Diagram`` with the deployable study's switch (its signal box and
    hand-back), around an untrained network of the configured architecture (``--graphviz``)."""
    from systems.learning import BayesianMLP

    network = BayesianMLP(5, 1, hidden_sizes=tuple(config.imitation.network.hidden_sizes))
    loop = config.deployable.switch_loop
    return assemble_rollout(config, network.eval(), loop, deployable=True).loop.diagram


def heldout_uncertainty(model, heldout, num_samples: int, seed: int) -> np.ndarray:
    """The learner's total uncertainty on held-out demonstration observations."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        prediction = mc_predict(
            model, torch.as_tensor(heldout.observations, dtype=torch.float32), num_samples
        )
    return prediction.total.numpy()[:, 0]


def _paper_thresholds(metrics: dict) -> dict[str, float]:
    """The per-scenario learned thresholds by the deployable study's family labels."""
    return {
        f"cart_mass={mass}": scenario["learned_threshold"]
        for mass, scenario in metrics["scenarios"].items()
    }


def _report(metrics: dict, timings: dict) -> str:
    """The job's ``report.md``: its tables as ``docs/results.md`` has them (one renderer,
    ``diagrams.reports.results_tables.state_section``), the wall time and the figures."""
    lines = [
        "# Fully observable cart-pole: learned switching threshold (CEM)",
        "",
        f"Wall time {timings['wall_seconds']:.0f} s with {timings['workers']} workers.",
        "",
        *state_section(metrics),
        "",
        "Figures: `cem_mass_<m>.png` (panels a-d as in the paper's Fig. 4)"
        + (", `deployable.png`." if "deployable" in metrics else "."),
    ]
    return "\n".join(lines) + "\n"


def _learner(config: CartPoleStateConfig, output: Path, progress: bool):
    """Demonstrations, held-out episodes and the trained policy (each reused when unchanged)."""
    task, loop = CartPoleTask(config.plant), (config.mpc, config.simulator)
    demonstrations, heldout = demonstration_stages(
        task, config.imitation, loop, output, True, progress, config.workers
    )
    model, training = training_stage(
        config.imitation, demonstrations, output / "policy.pt", True, progress
    )
    return model, training, heldout


def _scenarios(pool, config, start, sweep, output, metrics, timings, progress) -> list:
    """CEM and the arms for every cart mass; metrics written after each scenario. Returns the
    replays' ``(name, caption, spec)`` from the last cart mass's evaluation trials."""
    chosen = []
    for cart_mass in config.cart_masses:
        scenario = Scenario(
            label=f"m={cart_mass:g}",
            disturbance=parameter_change("cart_mass", cart_mass, config.expert_knows_disturbance),
            stream=int(round(cart_mass * 1000)),  # independent CEM draws per scenario
            checkpoint=output / f"cem_mass_{cart_mass:g}.json",
            description={"cart_mass": cart_mass},
        )
        timings[f"{cart_mass:g}"], result, outcomes = study_scenario(
            pool, config.cem, config.evaluation, start, sweep, scenario, progress
        )
        chosen = representative_specs(
            outcomes,
            config.evaluation.seed,
            scenario.disturbance,
            config.cem.disturbance_time_range,
            config.cem.duration,
        )
        metrics["scenarios"][f"{cart_mass:g}"] = result
        plot_scenario(
            result,
            output / f"cem_mass_{cart_mass:g}.png",
            f"Fully observable cart-pole, cart mass 1.0 -> {cart_mass:g}",
        )
        write_json(output / "metrics.json", metrics)  # partial results survive a crash
    return chosen


def run_cartpole_state(config: CartPoleStateConfig, progress: bool = True) -> dict:
    """The whole reproduction, once per training seed; writes the outputs and returns the
    (first seed's) metrics, with the spread over the seeds when there are several."""
    config.validate()
    if config.training_seeds == 1:
        return _run_once(config, progress)
    started = time.perf_counter()
    runs, seeds = _run_seeds(config, progress)
    metrics = _without_timings(runs[0])
    metrics["seed_spread"] = seed_spread(seeds, [_without_timings(run) for run in runs])
    timings = runs[0]["timings"] | {
        "per_seed_wall_seconds": [run["timings"]["wall_seconds"] for run in runs],
        "wall_seconds": time.perf_counter() - started,
    }
    report = _report(metrics, timings) + "\n".join(["", *spread_lines(metrics["seed_spread"])])
    output = Path(config.output_dir)
    return write_job_outputs(output, metrics, timings, yaml_dump_typed(config), report + "\n")


def _run_seeds(config: CartPoleStateConfig, progress: bool) -> tuple[list[dict], list[int]]:
    """The pipeline once per training seed (sharing the demonstrations)."""
    base, runs, seeds = Path(config.output_dir), [], []
    for repeat in range(config.training_seeds):
        run = copy.deepcopy(config)
        run.training_seeds = 1
        run.imitation.training_seed = config.imitation.training_seed + repeat
        if repeat > 0:
            run.output_dir = str(base / "seeds" / str(run.imitation.training_seed))
            _share_demonstrations(base, Path(run.output_dir))
        runs.append(_run_once(run, progress))
        seeds.append(run.imitation.training_seed)
    return runs, seeds


def _without_timings(metrics: dict) -> dict:
    return {key: value for key, value in metrics.items() if key != "timings"}


def _share_demonstrations(source: Path, target: Path) -> None:
    """The seeds share the demonstrations: copies them (their cache keys decide reuse)."""
    target.mkdir(parents=True, exist_ok=True)
    for name in ("demonstrations.npz", "heldout_demonstrations.npz"):
        if (source / name).exists() and not (target / name).exists():
            shutil.copy2(source / name, target / name)


def _run_once(config: CartPoleStateConfig, progress: bool) -> dict:
    """One training seed's pipeline; writes its outputs and returns its metrics."""
    started = time.perf_counter()
    output = Path(config.output_dir)
    output.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(output)  # a killed run's half-written files
    torch.set_num_threads(1)
    model, training, heldout = _learner(config, output, progress)
    samples, seed = config.policy.num_samples, config.imitation.training_seed
    uncertainty = heldout_uncertainty(model, heldout, samples, seed)
    mu0, sigma0, sweep = start_and_sweep(uncertainty, config.cem, config.evaluation)
    checkpoint = str(output / "policy.pt")
    factory = functools.partial(build_rollout, checkpoint, yaml_dump_typed(config))
    timings: dict = {"workers": config.workers, "training_seconds": training["train_seconds"]}
    metrics: dict = {
        "heldout": heldout_metrics(model, heldout, samples, seed),
        "training": {k: v for k, v in training.items() if k not in ("history", "train_seconds")},
        "initial_distribution": {"mu0": mu0, "sigma0": sigma0},
        "episode_duration_s": config.cem.duration,
        "disturbance_time_range_s": list(config.cem.disturbance_time_range),
        "scenarios": {},
    }
    with RolloutPool(factory, config.workers) as pool:
        (nominal,), _ = evaluate_thresholds(
            pool,
            [math.inf],
            config.evaluation.trials,
            parameter_change("cart_mass", 1.0, config.expert_knows_disturbance),
            config.cem.disturbance_time_range,
            config.cem.duration,
            config.evaluation.seed,
        )
        metrics["learner_alone_nominal"] = success_count(nominal)
        chosen = _scenarios(pool, config, (mu0, sigma0), sweep, output, metrics, timings, progress)
    if config.deployable.enabled:
        began = time.perf_counter()
        metrics["deployable"] = _deployable(
            config, factory, model, (heldout, uncertainty), metrics, progress
        )
        plot_deployable(metrics["deployable"], output / "deployable.png")
        timings["deployable_seconds"] = time.perf_counter() - began
    replays = write_replays(factory(), chosen, output) if config.replays else []
    timings["wall_seconds"] = time.perf_counter() - started
    report = _report(metrics, timings) + "\n" + replay_section(replays)
    return write_job_outputs(output, metrics, timings, yaml_dump_typed(config), report)


def _deployable(config: CartPoleStateConfig, factory, model, heldout, metrics, progress) -> dict:
    """The deployable study: every rule in its loop, the deployable study's expert in each
    (``heldout``: the held-out demonstrations and the policy's uncertainty on them)."""
    study = config.deployable
    heldout, uncertainty = heldout
    if study.switch_loop in ("forecast", "point_forecast"):
        risks = point_risks(
            CartPoleTask(config.plant),
            study,
            model,
            heldout.states,
            config.control_period,
            config.plant.force_limit,
        )
        mu0, sigma0 = initial_distribution(risks, config.cem.initial_quantiles)
        start = (min(mu0, study.largest_threshold()), sigma0)
    else:
        start = (metrics["initial_distribution"]["mu0"], metrics["initial_distribution"]["sigma0"])
    return run_deployable_stage(
        study,
        {loop: functools.partial(factory, loop=loop, deployable=True) for loop in LOOPS},
        config.workers,
        Path(config.output_dir),
        cem=config.cem,
        start=start,
        heldout_signal=uncertainty,
        paper_thresholds=_paper_thresholds(metrics),
        expert_knows=is_told(study.expert_model),
        progress=progress,
    )


def _summary(metrics: dict) -> list[str]:
    return [
        arms_summary(f"cart mass {mass}: ", scenario)
        for mass, scenario in metrics["scenarios"].items()
    ]


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    description = __doc__.splitlines()[0]
    run_job(
        argv,
        description,
        CartPoleStateConfig,
        "cartpole_state",
        run_cartpole_state,
        _summary,
        loop_picture,
    )


if __name__ == "__main__":
    main()
