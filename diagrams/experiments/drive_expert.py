"""The driving expert: identify an SSGP model of the rally car, then lap the oval with MPC-DDP
on it (and on the true model beside it), with and without a parked obstacle.

Stages: excited identification laps with the true-model expert
(``diagrams.experiments.driving.data``); the SSGP fit against a linear-regression baseline and a
mis-set bicycle on held-out laps; the expert on each model from ``trials`` seeded starts (position
and heading perturbed) for ``laps`` laps, then again with an obstacle parked on the centreline;
figures of one run, camera frames from the car, and a Meshcat replay. Outputs go to
``results/driving/expert/``.
"""

import dataclasses
import math
import time
from pathlib import Path

import numpy as np
from pydrake.common.yaml import yaml_dump_typed

from diagrams.experiments.driving.data import (
    DrivingDataConfig,
    collect_driving_data,
    identification_metrics,
)
from diagrams.experiments.driving.online import (
    OnlineStudyConfig,
    make_adaptive_expert,
    prequential_errors,
    samples,
)
from diagrams.experiments.driving.report import driving_figures, plot_online_errors
from diagrams.expert_rollout import ExpertRollout
from diagrams.reports.driving_tables import driving_section
from diagrams.runtime.backends import CallEach, run_ordered
from diagrams.runtime.cli import run_job
from diagrams.runtime.outputs import write_job_outputs
from diagrams.tasks.driving import (
    CONTROL_PERIOD,
    DrivingStartConfig,
    DrivingTask,
    driving_mpc_config,
)
from diagrams.tasks.driving_cost import TrackCostConfig
from systems.learning.ssgp import SsgpConfig
from systems.plants.bicycle import BicycleParams
from systems.plants.ssgp_bicycle import OUTPUT_NAMES
from systems.validation import check_config_tree, check_count, check_positive
from systems.world.track import OvalTrackConfig

MODELS = ("ssgp", "true")
"""The expert's two models: the learned one and the simulator's own."""


@dataclasses.dataclass
class DriveExpertConfig:
    """The driving expert job. Defaults are the job's embedded config.

    Attributes:
        output_dir: Where everything is written.
        track: The oval.
        car: The simulated car's physical constants.
        start: Where the trials start.
        data: The identification laps.
        heldout: Held-out laps (another seed) for the models' comparison.
        ssgp: The learned model's settings.
        cost: The expert's cost.
        horizon: The expert's horizon (knots of 0.02 s).
        trials: Seeded starts per model and condition.
        laps: Laps each trial must drive.
        obstacle_arc_length: Where the obstacle is parked on the centreline (m from the start
            line; ``None``: the top straight's middle, opposite the start line).
        collision_distance: A trial with the obstacle fails when the car's centre comes closer
            to the obstacle's centre than this (m): half the car's length plus the obstacle's
            radius.
        online: The online-learning study (the SSGP expert on a car with other tyres, its model
            frozen or learning as it drives).
        seed: Seed of the trials' starts.
        workers: Trial processes (results do not depend on it).
    """

    output_dir: str = "results/driving/expert"
    track: OvalTrackConfig = dataclasses.field(default_factory=OvalTrackConfig)
    car: BicycleParams = dataclasses.field(default_factory=BicycleParams)
    start: DrivingStartConfig = dataclasses.field(default_factory=DrivingStartConfig)
    data: DrivingDataConfig = dataclasses.field(default_factory=DrivingDataConfig)
    heldout: DrivingDataConfig = dataclasses.field(
        default_factory=lambda: DrivingDataConfig(runs=1, seed=1)
    )
    ssgp: SsgpConfig = dataclasses.field(
        default_factory=lambda: SsgpConfig(frequencies=60, fit_iterations=60)
    )  # 120 features per acceleration: held-out RMSE at the sensors' noise level
    cost: TrackCostConfig = dataclasses.field(default_factory=TrackCostConfig)
    horizon: int = 75  # 1.5 s
    trials: int = 100
    laps: float = 3.0  # the paper's test: three laps without leaving the track
    obstacle_arc_length: float | None = None
    collision_distance: float = 0.65  # 0.45 m half car + 0.2 m cone
    online: OnlineStudyConfig = dataclasses.field(default_factory=OnlineStudyConfig)
    seed: int = 2024
    workers: int = 2  # this machine's cores

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        owner = "DriveExpertConfig"
        check_config_tree(self, owner)
        check_count(owner, trials=self.trials, workers=self.workers)
        check_count(owner, minimum=2, horizon=self.horizon)
        check_positive(owner, laps=self.laps, collision_distance=self.collision_distance)
        for part in (
            self.track,
            self.car,
            self.start,
            self.data,
            self.heldout,
            self.ssgp,
            self.cost,
            self.online,
        ):
            part.validate()

    def task(self) -> DrivingTask:
        """The driving task these settings describe."""
        return DrivingTask(self.track, self.car, self.start)

    def duration(self) -> float:
        """A trial's length (s): ``laps`` laps at the target speed, 5 % more (a detour round
        the obstacle is longer than the centreline) and a second."""
        return 1.05 * self.laps * self.task().track.length / self.cost.target_speed + 1.0


def _obstacle(config: DriveExpertConfig) -> list[list[float]]:
    track = config.task().track
    s = config.obstacle_arc_length
    if s is None:
        s = track.length / 2.0  # the top straight's middle: half-way round from the start line
    x, y, _ = track.centreline(s)
    return [[float(x), float(y)]]


def _trial(arguments) -> dict:
    """One seeded trial (a worker's unit): ``(config, model or None, seed, obstacles)``."""
    config, model, seed, obstacles = arguments
    task = config.task()
    expert = task.make_expert(model, obstacles, config.cost, driving_mpc_config(config.horizon))
    rollout = ExpertRollout(task, expert, CONTROL_PERIOD, task.simulator_config())
    start = task.draw_start(np.random.default_rng((config.seed, seed)))
    episode = rollout.run(start, config.duration())
    states = episode.logs["state"]
    laps = task.laps(states)
    closest = task.closest_approach(states, obstacles)
    lateral = np.abs(task.track.lateral(states[:, 0], states[:, 1]))
    steering_rate = np.diff(episode.logs["control"][:, 0]) / CONTROL_PERIOD
    success = episode.success and laps >= config.laps - 0.01 and closest > config.collision_distance
    return {
        "success": bool(success),
        "laps": laps,
        "left_track": bool(episode.ended_early),
        "max_lateral_m": float(np.max(lateral)),
        "closest_approach_m": closest if math.isfinite(closest) else None,
        "steering_rate_rms": float(np.sqrt(np.mean(steering_rate**2))),
        "tick_ms": list(episode.solve_ms),
    }


ONLINE_ARMS = ("frozen", "online")
"""The online study's arms: the SSGP model fixed, and learning as the car drives."""


def _online_trial(arguments) -> dict:
    """One seeded drive of the online study: ``(config, model, seed, arm)``."""
    config, model, seed, arm = arguments
    car = dataclasses.replace(config.car, friction=config.online.friction)
    task = DrivingTask(config.track, car, config.start)
    mpc = driving_mpc_config(config.horizon)
    if arm == "online":
        expert = make_adaptive_expert(task, model, config.cost, mpc)
    else:
        expert = task.make_expert(model, (), config.cost, mpc)
    rollout = ExpertRollout(task, expert, CONTROL_PERIOD, task.simulator_config())
    start = task.draw_start(np.random.default_rng((config.seed, seed)))
    episode = rollout.run(start, config.duration())
    states = episode.logs["state"]
    inputs, outputs = samples(states, episode.logs["control"])
    errors = prequential_errors(model, inputs, outputs, learn=arm == "online")
    lap = max(1, int(len(errors) / max(config.laps, 1.0)))
    lateral = task.track.lateral(states[:, 0], states[:, 1])
    laps = task.laps(states)
    return {
        "success": bool(episode.success and laps >= config.laps - 0.01),
        "laps": laps,
        "left_track": bool(episode.ended_early),
        "lateral_rms_m": float(np.sqrt(np.mean(lateral**2))),
        "first_lap_rmse": np.sqrt(np.mean(errors[:lap] ** 2, axis=0)).tolist(),
        "last_lap_rmse": np.sqrt(np.mean(errors[-lap:] ** 2, axis=0)).tolist(),
        "errors": errors,
        "tick_ms": list(episode.solve_ms),
    }


def _online_summary(outcomes: list[dict]) -> dict:
    ticks = np.concatenate([o.pop("tick_ms") for o in outcomes])
    rmse = {
        key: dict(
            zip(OUTPUT_NAMES, np.median([o[key] for o in outcomes], axis=0).tolist(), strict=True)
        )
        for key in ("first_lap_rmse", "last_lap_rmse")
    }
    return {
        "successes": int(sum(o["success"] for o in outcomes)),
        "trials": len(outcomes),
        "left_track": int(sum(o["left_track"] for o in outcomes)),
        "median_lateral_rms_m": float(np.median([o["lateral_rms_m"] for o in outcomes])),
        **{f"median_{key}": value for key, value in rmse.items()},
        "tick_ms": {"median": float(np.median(ticks)), "p90": float(np.percentile(ticks, 90))},
    }


def _summary(outcomes: list[dict]) -> dict:
    ticks = np.concatenate([o.pop("tick_ms") for o in outcomes])
    successes = sum(o["success"] for o in outcomes)
    closest = [o["closest_approach_m"] for o in outcomes if o["closest_approach_m"] is not None]
    return {
        "successes": int(successes),
        "trials": len(outcomes),
        "left_track": int(sum(o["left_track"] for o in outcomes)),
        "worst_max_lateral_m": float(max(o["max_lateral_m"] for o in outcomes)),
        "fewest_laps": float(min(o["laps"] for o in outcomes)),
        "smallest_closest_approach_m": float(min(closest)) if closest else None,
        "median_steering_rate_rms": float(np.median([o["steering_rate_rms"] for o in outcomes])),
        "tick_ms": {"median": float(np.median(ticks)), "p90": float(np.percentile(ticks, 90))},
    }


def _drive_trials(config: DriveExpertConfig, model, progress: bool) -> tuple[dict, dict]:
    """Every model on every condition, and the online study's arms: ``({model: {condition:
    summary}, "online": {arm: summary}}, {arm: the first online trial's errors (n, 3)})``."""
    conditions = {"free": [], "obstacle": _obstacle(config)}
    jobs = [
        (name, condition, (config, model if name == "ssgp" else None, k, obstacles))
        for name in MODELS
        for condition, obstacles in conditions.items()
        for k in range(config.trials)
    ]
    online_jobs = [
        (config, model, k, arm) for arm in ONLINE_ARMS for k in range(config.online.trials)
    ]

    def mapped(function, arguments: list, description: str) -> list:
        label = description if progress else None
        return run_ordered(CallEach(function), arguments, config.workers, label, "spawn")

    outcomes = mapped(_trial, [job[2] for job in jobs], "drive trials")
    online = mapped(_online_trial, online_jobs, "online trials")
    results: dict = {name: {} for name in MODELS}
    for name in MODELS:
        for condition in conditions:
            picked = [
                o for job, o in zip(jobs, outcomes, strict=True) if job[:2] == (name, condition)
            ]
            results[name][condition] = _summary(picked)
    results["online"], first = _online_results(config, online)
    return results, first


def _online_results(config: DriveExpertConfig, online: list[dict]) -> tuple[dict, dict]:
    """The online study's outcomes (``ONLINE_ARMS`` in turn, ``online.trials`` each) as
    ``({arm: summary}, {arm: the first trial's errors})``."""
    count = config.online.trials
    per_arm = {
        arm: online[index * count : (index + 1) * count] for index, arm in enumerate(ONLINE_ARMS)
    }
    first = {arm: outcomes[0]["errors"] for arm, outcomes in per_arm.items()}
    for outcome in online:
        outcome.pop("errors")
    return {arm: _online_summary(outcomes) for arm, outcomes in per_arm.items()}, first


def run_drive_expert(config: DriveExpertConfig, progress: bool = True) -> dict:
    """The whole job; writes the outputs and returns the metrics."""
    config.validate()
    started = time.perf_counter()
    output = Path(config.output_dir)
    output.mkdir(parents=True, exist_ok=True)
    task = config.task()
    timings: dict = {"workers": config.workers}
    stage = time.perf_counter()
    train = collect_driving_data(task, config.data, stream=0, progress=progress)
    heldout = collect_driving_data(task, config.heldout, stream=1, progress=progress)
    timings["data_seconds"] = time.perf_counter() - stage
    stage = time.perf_counter()
    model, identification = identification_metrics(train, heldout, config.ssgp)
    timings["fit_seconds"] = time.perf_counter() - stage
    stage = time.perf_counter()
    driving, online_errors = _drive_trials(config, model, progress)
    online = driving.pop("online")
    timings["trials_seconds"] = time.perf_counter() - stage
    timings["tick_ms"] = _tick_times(driving, online)  # wall clock: out of metrics.json
    metrics = {
        "identification": identification,
        "driving": driving,
        "online": {"friction": config.online.friction, **online},
        "laps": config.laps,
        "trials": config.trials,
        "obstacle": _obstacle(config)[0],
        "track_length_m": task.track.length,
    }
    scene = DrivingTask(config.track, config.car, config.start, _obstacle(config))
    driving_figures(config, scene, model, heldout, _obstacle(config), output)
    plot_online_errors(
        online_errors,
        config.online.friction,
        config.car.friction,
        output / "ssgp_online_error.png",
    )
    timings["wall_seconds"] = time.perf_counter() - started
    section = driving_section(metrics | {"timings": timings})
    report = "\n".join(["# Driving expert", "", *section]) + "\n"
    return write_job_outputs(output, metrics, timings, yaml_dump_typed(config), report)


def _tick_times(driving: dict, online: dict) -> dict:
    """Each summary's ``tick_ms`` taken out: ``{model: {condition: ...}, "online": {arm: ...}}``."""
    ticks = {
        name: {c: s.pop("tick_ms") for c, s in conditions.items()}
        for name, conditions in driving.items()
    }
    ticks["online"] = {arm: summary.pop("tick_ms") for arm, summary in online.items()}
    return ticks


def _lines(metrics: dict) -> list[str]:
    lines = []
    for name in MODELS:
        for condition, summary in metrics["driving"][name].items():
            tick = metrics["timings"]["tick_ms"][name][condition]["median"]
            lines.append(
                f"{name} model, {condition}: {summary['successes']}/{summary['trials']} trials"
                f" drove {metrics['laps']} laps, median tick {tick:.1f} ms"
            )
    return lines


def loop_picture(config: DriveExpertConfig):
    """The expert's closed loop on the true model, with the obstacle (``--graphviz``)."""
    config.validate()
    task = config.task()
    expert = task.make_expert(
        None, _obstacle(config), config.cost, driving_mpc_config(config.horizon)
    )
    return ExpertRollout(task, expert, CONTROL_PERIOD, task.simulator_config()).loop.diagram


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    description = __doc__.splitlines()[0]
    run_job(
        argv, description, DriveExpertConfig, "drive_expert", run_drive_expert, _lines, loop_picture
    )


if __name__ == "__main__":
    main()
