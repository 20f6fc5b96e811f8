"""The camera learners' shared parts and the end-to-end learner: the DropoutVGG's config, the
rendered training frames, the cache keys that let a re-run reuse each fit, the rounds' rollouts,
and the end-to-end DropoutVGG (behaviour cloning, closed-loop checkpoint selection,
expert-relabelled DAgger). The perception learner is ``diagrams.experiments.vision.perception``."""

import copy
import dataclasses
import functools
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed

from diagrams.algorithms.dagger import Rounds, run_rounds
from diagrams.algorithms.loops import loop_boxes
from diagrams.algorithms.threshold import (
    evaluate_thresholds,
)
from diagrams.experiments.vision.config import (
    CartPoleVisionConfig,
    EndToEndLearnerConfig,
    PerceptionLearnerConfig,
    VisionNetworkConfig,
)
from diagrams.experiments.vision.frames import cached_frames
from diagrams.hybrid import MakeHybridRollout
from diagrams.imitation.cloning import (
    training_summary,
)
from diagrams.runtime.cache import ArtifactCache, settings_key
from diagrams.runtime.pool import RolloutPool
from diagrams.runtime.profile import stage
from diagrams.tasks.cartpole import CartPoleTask, state_to_observation
from diagrams.tasks.cartpole_camera import stack_frames, stack_indices
from systems.learning import (
    AuxiliaryTargetPolicy,
    BayesianMLP,
    BayesianMLPConfig,
    DropoutVGG,
    DropoutVGGConfig,
    NormalizedPolicy,
    PerceptionControlPolicy,
    PerceptionEnsemble,
    device_key,
    load_checkpoint,
    save_checkpoint,
    train_bayesian_policy,
)

_LOG = logging.getLogger(__name__)


def vgg_config(
    config: CartPoleVisionConfig,
    network: VisionNetworkConfig,
    output_dim: int = 1,
    **regularizers: float,
) -> DropoutVGGConfig:
    """The ``DropoutVGGConfig`` of ``network`` (input shape from the camera)."""
    return DropoutVGGConfig(
        input_shape=config.camera.observation_shape,
        output_dim=output_dim,
        channels=tuple(network.channels),
        convs_per_block=network.convs_per_block,
        hidden=network.hidden,
        init_dropout_p=network.init_dropout_p,
        input_dropout=network.input_dropout,
        faithful_variance=network.faithful_variance,
        **regularizers,
    )


def untrained_learner(config: CartPoleVisionConfig) -> torch.nn.Module:
    """A randomly initialised network of ``config``'s learner architecture (for timing: the
    cost of a decision does not depend on the weights)."""
    learner = config.learner
    shape = config.camera.observation_shape
    features = 5  # state_to_observation: x, xdot, sin, cos, thetadot
    if isinstance(learner, EndToEndLearnerConfig):
        if not learner.auxiliary_state:
            return DropoutVGG(vgg_config(config, learner.network)).eval()
        outputs = 1 + features  # the force, then the state
        network = DropoutVGG(vgg_config(config, learner.network, output_dim=outputs))
        scaling = (torch.zeros(shape), torch.ones(shape))
        normalized = NormalizedPolicy(network, *scaling, torch.zeros(outputs), torch.ones(outputs))
        return AuxiliaryTargetPolicy(normalized).eval()
    members = [
        NormalizedPolicy(
            DropoutVGG(vgg_config(config, learner.network, output_dim=features)),
            torch.zeros(shape),
            torch.ones(shape),
            torch.zeros(features),
            torch.ones(features),
        )
        for _ in range(int(learner.ensemble_size))
    ]
    perception = as_perception(members)
    controller = NormalizedPolicy(
        BayesianMLP(
            config=BayesianMLPConfig(
                input_dim=features,
                output_dim=1,
                hidden_sizes=tuple(learner.controller_hidden_sizes),
            )
        ),
        torch.zeros(features),
        torch.ones(features),
        torch.zeros(1),
        torch.ones(1),
    )
    return PerceptionControlPolicy(perception, controller).eval()


VISION_LOOPS = ("policy", "surprise")
"""The loops the camera job builds: its forecast needs a state estimate (the perception's),
which the forecast loops do not take yet."""


def build_vision_rollout(
    checkpoint: str,
    config_yaml: str,
    sampling: str | None = None,
    loop: str = "policy",
    deployable: bool = False,
    log_frames: bool = False,
):
    """Worker-side factory: the hybrid loop with the camera observation (picklable args).

    ``sampling`` overrides ``policy.sampling`` (to run full MC beside the fast scheme; full
    MC samples the trunk and reports no feature novelty, so under it a ``"novelty"`` signal
    is the state estimate's variances);
    ``loop`` names the switch's loop (``diagrams.algorithms.loops``: ``policy`` or
    ``surprise``, the camera job's); ``deployable`` gives the loop the deployable study's
    expert (``expert_model``); ``log_frames`` logs the camera's frame every tick (the DAgger
    rounds keep their learner's frames).
    """
    config = yaml_load_typed(schema=CartPoleVisionConfig, data=config_yaml)
    policy = config.policy
    if sampling is not None:
        policy = dataclasses.replace(policy, sampling=sampling)
        if sampling == "full" and policy.uncertainty_of == "novelty":
            policy = dataclasses.replace(policy, uncertainty_of="state")
    model, _ = load_checkpoint(checkpoint)
    return assemble_vision_rollout(config, model, policy, loop, deployable, log_frames)


def assemble_vision_rollout(
    config: CartPoleVisionConfig,
    model,
    policy,
    loop: str = "policy",
    deployable: bool = False,
    log_frames: bool = False,
):
    """The camera job's hybrid loop around ``model`` (``build_vision_rollout`` without the
    checkpoint): the paper's told expert, or with ``deployable`` the deployable study's."""
    from diagrams.tasks.cartpole_camera import CartPoleCameraObservation

    observation = CartPoleCameraObservation(config.camera, config.plant, with_novel_object=True)
    task = CartPoleTask(config.plant)
    if loop not in VISION_LOOPS:
        raise ValueError(f"the camera job runs the loops {VISION_LOOPS}, not {loop!r}")
    signal, switch = loop_boxes(
        task, config.deployable, loop, model, config.switch, config.control_period
    )
    return MakeHybridRollout(
        task,
        model,
        policy,
        config.mpc,
        switch=switch,
        observation=observation,
        observation_shape=observation.observation_shape,
        expert_model=config.deployable.expert_model if deployable else None,
        simulator_config=config.simulator,
        signal=signal,
        log_frames=log_frames,
    )


def vision_loop_picture(config: CartPoleVisionConfig):
    """The camera job's hybrid loop ``Diagram`` around an untrained learner (``--graphviz``)."""
    rollout = assemble_vision_rollout(
        config, untrained_learner(config), config.policy, config.deployable.switch_loop
    )
    return rollout.loop.diagram


def image_observations(
    demonstrations, config: CartPoleVisionConfig, progress: bool, name: str, subsample: int = 1
):
    """The stacked observations of every ``subsample``-th demonstration state, as
    ``[::subsample]`` keeps them: only the frames those stacks hold are rendered (kept in
    ``<name>_frames.npz``); returns ``(observations, frames_with_object)``.

    Raises RuntimeError if any frame's label image shows the novel object: the learner must
    never have seen it.
    """
    camera = config.camera
    stacks = stack_indices(demonstrations.episodes, camera.frames, camera.frame_interval)
    stacks = stacks[::subsample]
    needed, positions = np.unique(stacks, return_inverse=True)
    rendered, with_object = _rendered(demonstrations.states[needed], config, progress, name)
    if with_object:
        raise RuntimeError(f"{with_object} demonstration frames show the novel object")
    return rendered.frames[positions.reshape(stacks.shape)], with_object


def data_key(config: CartPoleVisionConfig, demonstrations) -> str:
    """What every camera fit depends on besides its learner's settings."""
    return settings_key(
        camera=config.camera,
        demonstrations=demonstrations.config_yaml,
        seed=config.training_seed,
        subsample=config.training_subsample,
        threads=config.training_threads,
        device=device_key(config.training_device),
    )


def _training_key(config: CartPoleVisionConfig, demonstrations) -> str:
    """What the end-to-end fit depends on (a checkpoint is reused only if it matches)."""
    learner = config.learner
    return settings_key(
        data=data_key(config, demonstrations),
        network=learner.network,
        training=learner.training,
        selection=learner.selection,
        auxiliary_state=learner.auxiliary_state,
    )


def end_to_end_targets(config: CartPoleVisionConfig, states, controls) -> np.ndarray:
    """The end-to-end fit's targets: the force, with the state beside it under
    ``auxiliary_state`` (``[force, x, xdot, sin theta, cos theta, thetadot]``)."""
    controls = np.asarray(controls, dtype=float).reshape(len(controls), -1)
    if not config.learner.auxiliary_state:
        return controls
    return np.column_stack([controls, state_to_observation(np.asarray(states))])


def as_end_to_end_learner(config: CartPoleVisionConfig, network: torch.nn.Module):
    """The fitted network as the policy reads it: the force outputs alone under
    ``auxiliary_state`` (``AuxiliaryTargetPolicy``), else the network itself."""
    if config.learner.auxiliary_state:
        return AuxiliaryTargetPolicy(network)
    return network


def _fitted_network(model: torch.nn.Module) -> torch.nn.Module:
    """The network a refit trains: inside an ``AuxiliaryTargetPolicy``, or ``model`` itself."""
    return model.network if isinstance(model, AuxiliaryTargetPolicy) else model


def _learner_alone_success(
    config: CartPoleVisionConfig, model: torch.nn.Module, path: Path
) -> float:
    """Success rate of ``model`` driving alone on the selection's seeded starts (no objects).

    The model is written to ``path`` for the worker processes and removed afterwards.
    """
    selection = config.learner.selection
    save_checkpoint(path, model, {})
    try:
        factory = functools.partial(build_vision_rollout, str(path), yaml_dump_typed(config))
        with RolloutPool(factory, config.workers) as pool:
            (result,), _ = evaluate_thresholds(
                pool,
                [math.inf],
                selection.trials,
                None,
                config.cem.disturbance_time_range,
                selection.duration,
                selection.seed,
            )
    finally:
        path.unlink(missing_ok=True)
    return result["success_rate"]


def select_weights(
    config: CartPoleVisionConfig,
    result,
    path: Path,
    first_epoch: int,
    starting_model: torch.nn.Module | None = None,
    wrap=lambda network: network,
) -> tuple[torch.nn.Module, dict]:
    """Picks a fit's weights by the learner's ``selection`` (``CheckpointSelectionConfig``).

    Args:
        config: The experiment (its selection, workers, camera and expert).
        result: The fit's ``TrainingResult`` (with snapshots for the closed-loop method).
        path: The checkpoint being made; candidates are written beside it while evaluated.
        first_epoch: Snapshots before this epoch are not candidates.
        starting_model: For a refit, the network it started from (a candidate too, listed as
            epoch 0; it wins only if it succeeds strictly more often).
        wrap: ``network -> policy``: how the fit's networks are driven (and returned).

    Returns:
        ``(model, summary)``; the summary lists every candidate's epoch, validation NLL and
        learner-alone success rate, and the chosen epoch.
    """
    selection = config.learner.selection
    selection.validate()
    if selection.method == "validation_nll":
        return wrap(result.model), {"method": selection.method, "chosen_epoch": result.best_epoch}
    history = result.history.val_nll
    candidates = [(result.best_epoch, wrap(result.model), float(result.val_nll))]
    candidates += [
        (epoch, wrap(result.policy_at(epoch)), float(history[epoch - 1]))
        for epoch in sorted(result.snapshots)
        if epoch >= first_epoch and epoch != result.best_epoch
    ]
    if len(candidates) == 1 and starting_model is None:
        _LOG.warning(
            "closed-loop selection has one candidate: no snapshots from epoch %d on", first_epoch
        )
    if starting_model is not None:
        candidates.append((0, starting_model, math.inf))
    rows = []
    for epoch, model, nll in candidates:
        success = _learner_alone_success(
            config, model, path.with_name(f"{path.stem}.candidate_{epoch}.pt")
        )
        _LOG.info("selection: epoch %d, NLL %.4f, learner alone %.2f", epoch, nll, success)
        rows.append({"epoch": epoch, "validation_nll": nll, "learner_success_rate": success})
    # Most successes first, then the lower NLL (the starting network's is inf: it loses ties).
    best = min(
        range(len(rows)),
        key=lambda i: (-rows[i]["learner_success_rate"], rows[i]["validation_nll"]),
    )
    summary = {
        "method": selection.method,
        "trials": selection.trials,
        "candidates": rows,
        "chosen_epoch": rows[best]["epoch"],
    }
    return candidates[best][1], summary


def fit_or_reuse(
    path: Path, key: str, reuse: bool, fit, select=None
) -> tuple[torch.nn.Module, dict]:
    """Loads ``path`` if its key matches (and ``reuse``), else runs ``fit()`` and saves it.

    ``select(result) -> (model, selection summary)`` picks the weights to keep (default: the
    fit's best validation NLL).
    """
    model, extra = ArtifactCache(reuse).checkpoint(path, key, lambda: fitted(fit, select))
    return model, extra["summary"]


def fitted(fit, select) -> tuple[torch.nn.Module, dict]:
    """Runs ``fit()`` and ``select``; ``(model, {"summary": ...})``."""
    start = time.perf_counter()
    result = fit()
    model, selection = (result.model, None) if select is None else select(result)
    summary = training_summary(result, time.perf_counter() - start) | {
        "val_nll_history": [float(v) for v in result.history.val_nll],
    }
    if selection is not None:
        summary["selection"] = selection
    return model, {"summary": summary}


def train_vision_policy(
    config: CartPoleVisionConfig, observations: np.ndarray, demonstrations, path: Path, progress
):
    """Trains (or reuses) the DropoutVGG on every ``training_subsample``-th demonstration tick
    (``observations`` holds those ticks' stacks only, ``image_observations``).

    Returns ``(model, training summary)``.
    """

    keep = slice(None, None, config.training_subsample)
    targets = end_to_end_targets(config, demonstrations.states[keep], demonstrations.controls[keep])

    def factory(weight_regularizer: float, dropout_regularizer: float) -> DropoutVGG:
        return DropoutVGG(
            vgg_config(
                config,
                config.learner.network,
                output_dim=targets.shape[1],
                weight_regularizer=weight_regularizer,
                dropout_regularizer=dropout_regularizer,
            )
        )

    return fit_or_reuse(
        path,
        _training_key(config, demonstrations),
        config.reuse,
        lambda: train_bayesian_policy(
            factory,
            observations,
            targets,
            config.learner.training,
            seed=config.training_seed,
            progress=progress,
            device=config.training_device,
        ),
        lambda result: select_weights(
            config,
            result,
            path,
            config.learner.selection.first_epoch,
            wrap=functools.partial(as_end_to_end_learner, config),
        ),
    )


def visit_observations(config: CartPoleVisionConfig, visits: dict) -> np.ndarray:
    """The stacked observations of a round's visited states, from the frames the learner's
    own rollouts rendered and logged (``Rounds.frames``), stacked per episode as in the loop.
    The rounds run no disturbance, so no frame shows the novel object."""
    camera = config.camera
    frames = np.asarray(visits["frames"]).reshape(-1, *camera.frame_shape)
    with stage("stack"):
        return stack_frames(frames, visits["episodes"], camera.frames, camera.frame_interval)


def _rendered(states, config: CartPoleVisionConfig, progress: bool, name: str):
    """``(RenderedFrames, frames showing the novel object)`` of ``states``, each rendered by the
    job's camera with its label image checked (the frames kept in
    ``<output_dir>/<name>_frames.npz``, reused while their key matches)."""
    with stage("render"):
        rendered = cached_frames(
            Path(config.output_dir) / f"{name}_frames.npz",
            states,
            config.camera,
            config.plant,
            check_labels=True,
            workers=config.workers,
            progress=progress,
            reuse=config.reuse,
        )
    return rendered, int(np.count_nonzero(rendered.novel_object_pixels != 0))


def rounds_of(config: CartPoleVisionConfig) -> Rounds:
    """The DAgger settings of ``config`` for ``run_rounds``: the perception learner's rounds
    need no expert labels (its targets are the visited states)."""
    dagger = config.dagger
    return Rounds(
        output_dir=Path(config.output_dir),
        seed=dagger.seed,
        episodes=dagger.episodes,
        duration=dagger.duration,
        disturbance_time_range=tuple(config.cem.disturbance_time_range),
        workers=config.workers,
        reuse=config.reuse,
        expert_labels=not isinstance(config.learner, PerceptionLearnerConfig),
        frames=True,  # the refits stack the frames the rounds' rollouts rendered
    )


def rollout_factory(config: CartPoleVisionConfig):
    """``checkpoint -> rollout`` for the rounds' workers (picklable; its rollouts log their
    frames, ``Rounds.frames``). The rounds' learner drives alone, so it reads no switching
    signal; a round's policy has no novelty yet (it is fitted after the last round), so with
    ``uncertainty_of = "novelty"`` it reports the state estimate's variances instead (under
    the same scheme, so the rounds drive as the final policy does)."""
    if config.policy.uncertainty_of == "novelty":
        policy = dataclasses.replace(config.policy, uncertainty_of="state")
        config = dataclasses.replace(config, policy=policy)
    return functools.partial(_rollout_of, yaml_dump_typed(config))


def _rollout_of(config_yaml: str, checkpoint: str):
    return build_vision_rollout(checkpoint, config_yaml, log_frames=True)


def dagger_stage(
    config: CartPoleVisionConfig,
    model: torch.nn.Module,
    checkpoint: Path,
    observations: np.ndarray,
    demonstrations,
    progress: bool,
) -> tuple[torch.nn.Module, Path, list[dict]]:
    """The learner's ``dagger_rounds`` expert-relabelled DAgger rounds after the cloning fit.

    Returns the final model, its checkpoint and one summary per round (``run_rounds``).
    """
    dagger = config.dagger
    dagger.validate()
    keep = slice(None, None, config.training_subsample)
    observation_parts = [observations]
    label_parts = [
        end_to_end_targets(config, demonstrations.states[keep], demonstrations.controls[keep])
    ]
    output = Path(config.output_dir)

    def refit(round_index: int, visits: dict, key: str):
        observation_parts.append(visit_observations(config, visits))
        label_parts.append(end_to_end_targets(config, visits["states"], visits["labels"]))
        starting_network = copy.deepcopy(model_box[0])  # a selection candidate the refit leaves
        # fine-tuned in place, with its observation and target scaling
        network = _fitted_network(model_box[0])
        path = output / f"policy_dagger_{round_index}.pt"
        refitted, summary = fit_or_reuse(
            path,
            key,
            config.reuse,
            # Called only when no matching checkpoint exists: the 2 GB concatenation with it.
            lambda: train_bayesian_policy(
                network,
                np.concatenate(observation_parts),
                np.concatenate(label_parts),
                learner.dagger_training,
                seed=config.training_seed + 1 + round_index,
                progress=progress,
                device=config.training_device,
            ),
            # The refit may be worse than the network it started from: that one competes too.
            lambda result: select_weights(
                config,
                result,
                path,
                1,
                starting_model=starting_network,
                wrap=functools.partial(as_end_to_end_learner, config),
            ),
        )
        model_box[0] = refitted
        return refitted, path, summary, sum(len(part) for part in label_parts)

    model_box = [model]
    learner = config.learner
    key = settings_key(
        fit=_training_key(config, demonstrations),
        rounds=learner.dagger_rounds,
        refit=learner.dagger_training,
    )
    return run_rounds(
        rounds_of(config),
        rollout_factory(config),
        learner.dagger_rounds,
        (model, checkpoint),
        key,
        "round",
        refit,
    )


def as_perception(members: list[torch.nn.Module]) -> torch.nn.Module:
    """One member as it is, several as a ``PerceptionEnsemble``."""
    return members[0] if len(members) == 1 else PerceptionEnsemble(members)
