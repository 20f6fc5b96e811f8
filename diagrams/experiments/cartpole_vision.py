"""The partially observable cart-pole experiment of the paper, end to end, from camera images.

Only the observation, the network and the disturbance differ from the fully observable job;
both run the same threshold study (``diagrams.algorithms.threshold``):

* observation: ``CartPoleCameraObservation`` renders the cart-pole (``RenderEngineVtk``, EGL)
  and stacks the last grayscale frames; the learner never sees the state, the expert does;
* network: ``DropoutVGG`` (spatial concrete dropout in the conv blocks, a concrete-dropout
  head, split mean / log-variance output). By default (``PerceptionLearnerConfig``) it is the
  perception of a ``PerceptionControlPolicy``: a deep ensemble of them (``PerceptionEnsemble``)
  learns the state each rendered frame stack shows (the faithful heteroscedastic loss), a
  Bayesian MLP controller learns the expert's force from the state, and perception DAgger
  rounds refit every member on the frames the learner itself visits
  (``PerceptionLearnerConfig``); the switch compares the epistemic variance of the state
  estimate (``PolicyConfig.uncertainty_of = "state"``). ``EndToEndLearnerConfig`` clones the
  expert's force straight from the frames with the paper's heteroscedastic loss, then
  expert-relabelled DAgger rounds refit it;
* disturbance: at ``t'`` a never-seen object (shape, size, grey level, position drawn from
  ``NovelObjectConfig``) appears in the camera's view, with a perception role only.

Pipeline: expert demonstrations (the same DART runs as the state-based job) -> each recorded
state rendered by the same camera diagram and stacked as ``ImageStack`` stacks in the loop
(the label images prove no training frame shows the object) -> the learner's training (and its
DAgger rounds, whose frames are checked the same way) -> learner
alone without objects -> uncertainty before vs after the object appears (AUROC) for full MC and
the fast head-only scheme -> CEM threshold -> the arms on 100 fresh trials -> mean uncertainty
against object size.

Writes ``results/cartpole_vision/``: ``metrics.json``, ``report.md``, ``timings.json``,
``cem_vision.png`` (the paper's four panels), ``uncertainty_vs_size.png``,
``uncertainty_auroc.png``, ``frames.png`` (what the network sees), the checkpoints.

Run ``safe-mpc-cartpole-vision [--config_name tiny] [--config_text YAML] [--workers N]``.
"""

import dataclasses
import functools
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
from pydrake.common.yaml import yaml_dump_typed

from diagrams.algorithms import threshold
from diagrams.algorithms.deployable import run_deployable_stage
from diagrams.disturbances import NovelObjectFamily
from diagrams.experiments.vision.checks import (
    plot_auroc,
    plot_frames,
    plot_size,
    size_relation,
    threshold_unit,
    uncertainty_label,
    uncertainty_separation,
)
from diagrams.experiments.vision.config import CartPoleVisionConfig, PerceptionLearnerConfig
from diagrams.experiments.vision.learners import (
    VISION_LOOPS,
    build_vision_rollout,
    dagger_stage,
    image_observations,
    train_vision_policy,
    vision_loop_picture,
)
from diagrams.experiments.vision.perception import perception_stage
from diagrams.expert_models import is_told
from diagrams.imitation.cloning import (
    demonstrations_stage,
    predict_in_chunks,
    prediction_metrics,
)
from diagrams.reports.deployable_report import plot_deployable
from diagrams.reports.markdown import fmt, stage_lines, table
from diagrams.reports.replays import replay_section, representative_specs, write_replays
from diagrams.reports.results_tables import vision_section
from diagrams.runtime.cli import arms_summary, run_job
from diagrams.runtime.outputs import (
    without_keys,
    write_job_outputs,
    write_json,
)
from diagrams.runtime.pool import RolloutPool
from diagrams.runtime.profile import StageProfile, stage
from diagrams.tasks.cartpole import CartPoleTask
from systems.atomic import remove_stale_temporaries
from systems.policy import SAMPLING_SCHEMES, uncertainty_columns
from systems.switch import UNCERTAINTY_NAMES

_LOG = logging.getLogger(__name__)


# -- figures and report ---------------------------------------------------------------------


def _chosen_row(selection: dict) -> dict | None:
    """The selection table's row of the chosen epoch (None for the NLL-only method)."""
    for row in selection.get("candidates", []):
        if row["epoch"] == selection["chosen_epoch"]:
            return row
    return None


def _kept_weights(metrics: dict) -> list[str]:
    """Per fit (cloning, each DAgger round) which epoch's weights were kept, and why."""
    fits = [("behaviour cloning", metrics["training"])] + [
        (f"DAgger round {r['round']}", r["training"]) for r in metrics["dagger"]
    ]
    kept = []
    for name, fit in fits:
        selection = fit.get("selection")
        if selection is None:
            continue
        text = f"{name}: epoch {selection['chosen_epoch']} ({selection['method']}"
        row = _chosen_row(selection)
        if row is not None:
            text += f", alone {row['learner_success_rate']:.2f} on {selection['trials']} starts"
        kept.append(text + ")")
    return kept


def _report(metrics: dict, timings: dict) -> str:
    """The job's ``report.md``: its tables as ``docs/results.md`` has them (one renderer,
    ``diagrams.reports.results_tables.vision_section``), the weights kept, the decision times
    and the figures."""
    kept = _kept_weights(metrics)
    decisions = [
        [scheme, fmt(timings["decision_ms"].get(scheme), ".2f")]
        for scheme in metrics["uncertainty_separation"]
    ]
    lines = [
        "# Partially observable cart-pole (camera images): learned switching threshold",
        "",
        f"Wall time {timings['wall_seconds']:.0f} s with {timings['workers']} workers.",
        "",
        *([f"Weights kept: {'; '.join(kept)}.", ""] if kept else []),
        *vision_section(metrics),
        "",
        "Decision time per sampling scheme (median, wall clock):",
        "",
        *table(["sampling", "decision ms"], decisions),
        "",
        "Where the wall time went (`timings.json` `stages`):",
        "",
        *stage_lines(timings["stages"]),
        "",
        "Figures: `cem_vision.png` (panels a-d as in the paper), `uncertainty_vs_size.png`,"
        " `uncertainty_auroc.png`, `frames.png`"
        + (", `deployable.png`." if "deployable" in metrics else "."),
    ]
    return "\n".join(lines) + "\n"


# -- the job --------------------------------------------------------------------------------


def _train(config: CartPoleVisionConfig, observations, demonstrations, timings, progress):
    """The configured learner with its DAgger rounds: ``(model, checkpoint, training, rounds)``."""
    began = time.perf_counter()
    if isinstance(config.learner, PerceptionLearnerConfig):
        model, checkpoint, training, rounds = perception_stage(
            config, observations, demonstrations, progress
        )
        timings["training_seconds"] = training["train_seconds"]
        timings["dagger_seconds"] = sum(r["training"]["train_seconds"] for r in rounds)
        timings["perception_stage_seconds"] = time.perf_counter() - began
        return model, checkpoint, training, rounds
    checkpoint = Path(config.output_dir) / "policy.pt"
    with stage("cloning"):
        model, training = train_vision_policy(
            config, observations, demonstrations, checkpoint, progress
        )
    timings["training_seconds"] = training["train_seconds"]
    began = time.perf_counter()
    with stage("dagger"):
        model, checkpoint, rounds = dagger_stage(
            config, model, checkpoint, observations, demonstrations, progress
        )
    timings["dagger_seconds"] = time.perf_counter() - began
    return model, checkpoint, training, rounds


def _calibration(config: CartPoleVisionConfig, model, heldout_observations, heldout):
    """One MC pass over the held-out frames: the calibration and the switching uncertainty."""
    prediction = predict_in_chunks(
        model,
        heldout_observations,
        config.policy.num_samples,
        config.training_seed,
        predict=SAMPLING_SCHEMES[config.policy.sampling],
    )
    held = prediction_metrics(prediction, heldout.controls)
    _LOG.info("held-out RMSE %.2f N, coverage %.3f", held["rmse"], held["coverage_95"])
    switch_index = UNCERTAINTY_NAMES.index(config.switch.uncertainty)
    uncertainty = uncertainty_columns(prediction, config.policy.uncertainty_of)[:, switch_index]
    return held, uncertainty


def _threshold_study(pool, config: CartPoleVisionConfig, start, sweep, metrics, timings, progress):
    """Learner alone without objects, then CEM and the arms with a novel object at ``t'``;
    returns the replays' ``(name, caption, spec)``."""
    checks = config.checks
    with stage("learner_alone"):
        (nominal,), _ = threshold.evaluate_thresholds(
            pool,
            [math.inf],
            checks.learner_alone_trials,
            None,
            config.cem.disturbance_time_range,
            checks.learner_alone_duration,
            checks.seed,
        )
    metrics["learner_alone"] = threshold.success_count(nominal)
    metrics["learner_alone_success_rate"] = nominal["success_rate"]
    _LOG.info("learner alone without objects: %s", metrics["learner_alone"])
    scenario = threshold.Scenario(
        label="vision",
        disturbance=NovelObjectFamily(config.novel_objects),
        stream=0,
        checkpoint=Path(config.output_dir) / "cem_vision.json",
        description={"cart_mass": None},
    )
    with stage("threshold_study"):
        timings["scenario"], result, outcomes = threshold.study_scenario(
            pool, config.cem, config.evaluation, start, sweep, scenario, progress
        )
    metrics["scenario"] = result | {"novel_objects": dataclasses.asdict(config.novel_objects)}
    metrics["uncertainty_vs_object_size"] = size_relation(outcomes["learner_only"])
    window, duration = config.cem.disturbance_time_range, config.cem.duration
    seed = config.evaluation.seed
    return representative_specs(outcomes, seed, scenario.disturbance, window, duration)


def _deployable(factory, config: CartPoleVisionConfig, start, uncertainty, metrics, progress):
    """The deployable switch's study on loops with its own expert (``deployable.expert_model``),
    one pool per loop the camera job builds (``VISION_LOOPS``); the paper's arm uses the object
    scenario's learned threshold for every family."""
    deployable_factory = functools.partial(factory, deployable=True)
    factories = {loop: functools.partial(deployable_factory, loop=loop) for loop in VISION_LOOPS}
    deployable = run_deployable_stage(
        config.deployable,
        factories,
        config.workers,
        Path(config.output_dir),
        cem=config.cem,
        start=start,
        heldout_signal=uncertainty,
        paper_thresholds={"novel object": metrics["scenario"]["learned_threshold"]},
        expert_knows=is_told(config.deployable.expert_model),
        progress=progress,
        novel_objects=config.novel_objects,
    )
    plot_deployable(deployable, Path(config.output_dir) / "deployable.png")
    return deployable


def _closed_loop(config, checkpoint, start, sweep, uncertainty, metrics, timings, progress):
    """The AUROC under each sampling scheme; the threshold study (and the deployable switch's)
    under the configured one. Returns the configured scheme's runs with an object and the
    replays written."""
    config_yaml = yaml_dump_typed(config)
    timings["decision_ms"] = {}
    schemes = [config.policy.sampling]
    if config.checks.compare_sampling:  # the deterministic pass has no sampled variance
        novelty = config.policy.uncertainty_of == "novelty"
        schemes += [
            s for s in SAMPLING_SCHEMES if s != config.policy.sampling and (s != "mean" or novelty)
        ]
    object_runs, replays = None, []
    for scheme in schemes:
        factory = functools.partial(build_vision_rollout, str(checkpoint), config_yaml, scheme)
        with RolloutPool(factory, config.workers) as pool:
            began = time.perf_counter()
            with stage(f"auroc_{scheme}"):
                separation, runs, twins = uncertainty_separation(pool, config, scheme)
            metrics["uncertainty_separation"][scheme] = separation
            _LOG.info("%s sampling: AUROC %.3f", scheme, separation["auroc"])
            decisions = [r.median_decision_ms for r in runs + twins]
            timings["decision_ms"][scheme] = float(np.median(decisions))
            timings[f"auroc_seconds_{scheme}"] = time.perf_counter() - began
            if scheme != config.policy.sampling:
                continue
            object_runs = runs
            chosen = _threshold_study(pool, config, start, sweep, metrics, timings, progress)
            write_json(Path(config.output_dir) / "metrics.json", metrics)  # survives a crash
            if config.replays:
                with stage("replays"):
                    replays = write_replays(factory(), chosen, Path(config.output_dir))
            if config.deployable.enabled:
                began = time.perf_counter()
                with stage("deployable"):
                    metrics["deployable"] = _deployable(
                        factory, config, start, uncertainty, metrics, progress
                    )
                timings["deployable_seconds"] = time.perf_counter() - began
    separation = metrics["uncertainty_separation"]
    if {"full", "head"} <= separation.keys():
        metrics["fast_scheme_auroc_gap"] = abs(
            separation["full"]["auroc"] - separation["head"]["auroc"]
        )
    return object_runs, replays


def _figures(config: CartPoleVisionConfig, metrics: dict, object_runs, heldout) -> None:
    output = Path(config.output_dir)
    threshold.plot_scenario(
        metrics["scenario"],
        output / "cem_vision.png",
        "Partially observable cart-pole (images), novel object at t'",
        unit=threshold_unit(config),
    )
    label = uncertainty_label(config)
    plot_size(metrics["uncertainty_vs_object_size"], output / "uncertainty_vs_size.png", label)
    plot_auroc(object_runs, output / "uncertainty_auroc.png", config.policy.sampling, label)
    interval = config.camera.frame_interval
    stack_states = heldout.states[50 : 51 + (config.camera.frames - 1) * interval : interval]
    plot_frames(config, stack_states, output / "frames.png")


def _data(config: CartPoleVisionConfig, timings: dict, progress: bool):
    """Demonstrations and held-out episodes, and their rendered, stacked frames."""
    output = Path(config.output_dir)
    task, loop = CartPoleTask(config.plant), (config.mpc, config.simulator)
    with stage("demonstrations"):
        demonstrations, heldout = (
            demonstrations_stage(
                task, part, loop, output / name, config.reuse, progress, config.workers
            )
            for part, name in (
                (config.demonstrations, "demonstrations.npz"),
                (config.heldout, "heldout_demonstrations.npz"),
            )
        )
    began = time.perf_counter()
    with stage("frames"):
        frames = image_observations(
            demonstrations, config, progress, "demonstrations", config.training_subsample
        )
        heldout_frames = image_observations(heldout, config, progress, "heldout_demonstrations")
    timings["render_seconds"] = time.perf_counter() - began
    return demonstrations, heldout, frames, heldout_frames


def run_cartpole_vision(config: CartPoleVisionConfig, progress: bool = True) -> dict:
    """The whole vision reproduction; writes the outputs and returns the metrics
    (``timings.json`` holds where the time went: ``stages``, ``diagrams.runtime.profile``)."""
    config.validate()
    started = time.perf_counter()
    output = Path(config.output_dir)
    output.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(output)  # a killed run's half-written files
    profile = StageProfile()
    with profile.active():
        metrics, timings, replays = _run(config, progress)
    timings["stages"] = profile.summary()
    timings["wall_seconds"] = time.perf_counter() - started
    report = _report(metrics, timings) + "\n" + replay_section(replays)
    return write_job_outputs(output, metrics, timings, yaml_dump_typed(config), report)


def _run(config: CartPoleVisionConfig, progress: bool) -> tuple[dict, dict, list]:
    """The pipeline's stages: ``(metrics, timings, replays)``."""
    torch.set_num_threads(max(1, config.training_threads))
    timings: dict = {"workers": config.workers}
    demonstrations, heldout, frames, heldout_frames = _data(config, timings, progress)
    (observations, with_object), (heldout_observations, heldout_with_object) = (
        frames,
        heldout_frames,
    )
    del frames, heldout_frames
    with stage("training"):
        model, checkpoint, training, rounds = _train(
            config, observations, demonstrations, timings, progress
        )
    del observations
    with stage("calibration"):
        held, uncertainty = _calibration(config, model, heldout_observations, heldout)
    del heldout_observations
    mu0, sigma0, sweep = threshold.start_and_sweep(uncertainty, config.cem, config.evaluation)
    torch.set_num_threads(1)
    metrics: dict = {
        "training_frames_with_object": with_object + heldout_with_object,
        "training_frames": int(len(demonstrations) + len(heldout)),
        "heldout": held,
        # Wall-clock fit times go to timings.json only, at every depth (ensemble members too).
        "training": without_keys(training, ("train_seconds",)),
        "dagger": without_keys(rounds, ("train_seconds",)),
        "initial_distribution": {"mu0": mu0, "sigma0": sigma0},
        "episode_duration_s": config.cem.duration,
        "disturbance_time_range_s": list(config.cem.disturbance_time_range),
        "uncertainty_separation": {},
        "switching_uncertainty": uncertainty_label(config),
    }
    start = (mu0, sigma0)
    object_runs, replays = _closed_loop(
        config, checkpoint, start, sweep, uncertainty, metrics, timings, progress
    )
    with stage("figures"):
        _figures(config, metrics, object_runs, heldout)
    return metrics, timings, replays


def _summary(metrics: dict) -> list[str]:
    aurocs = ", ".join(
        f"{scheme} {values['auroc']:.3f}"
        for scheme, values in metrics["uncertainty_separation"].items()
    )
    return [
        f"learner alone (no objects): {metrics['learner_alone']}",
        f"AUROC by sampling scheme: {aurocs}",
        arms_summary("", metrics["scenario"]),
    ]


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    description = __doc__.splitlines()[0]
    job = "cartpole_vision"
    run_job(
        argv,
        description,
        CartPoleVisionConfig,
        job,
        run_cartpole_vision,
        _summary,
        vision_loop_picture,
    )


if __name__ == "__main__":
    main()
