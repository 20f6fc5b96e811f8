"""The perception camera learner: a deep ensemble of DropoutVGG perceptions fitted to the
rendered frames' states, a Bayesian MLP controller on the state, and perception DAgger rounds
that refit every member on the frames the learner itself visits."""

import dataclasses
import functools
import logging
from pathlib import Path

import numpy as np
import torch

from diagrams.algorithms.dagger import run_rounds
from diagrams.experiments.vision.config import CartPoleVisionConfig
from diagrams.experiments.vision.learners import (
    as_perception,
    data_key,
    fit_or_reuse,
    rollout_factory,
    rounds_of,
    vgg_config,
    visit_observations,
)
from diagrams.experiments.vision.members import MemberFit, fit_members, threads_per_member
from diagrams.runtime.cache import KEY_ENTRY, settings_key
from diagrams.runtime.profile import stage
from diagrams.tasks.cartpole import state_to_observation
from systems.learning import (
    BayesianMLPConfig,
    DropoutVGG,
    DropoutVGGConfig,
    PerceptionControlPolicy,
    load_checkpoint,
    save_checkpoint,
    train_bayesian_policy,
)
from systems.learning.dropout import dropout_sampling
from systems.learning.feature_novelty import FeatureNovelty

_LOG = logging.getLogger(__name__)


def _member_path(output: Path, stem: str, member: int) -> Path:
    """``stem.pt`` for member 0 (a single perception's file), ``stem_member_M.pt`` after."""
    return output / (f"{stem}.pt" if member == 0 else f"{stem}_member_{member}.pt")


def _ensemble_summary(summaries: list[dict]) -> dict:
    """Member 0's fit summary, with every member's beside it and their summed seconds."""
    if len(summaries) == 1:
        return summaries[0]
    return summaries[0] | {
        "train_seconds": float(sum(summary["train_seconds"] for summary in summaries)),
        "members": summaries,
    }


def _perception_network(
    template: DropoutVGGConfig, weight_regularizer: float, dropout_regularizer: float
) -> DropoutVGG:
    """The perception's ``DropoutVGG`` with the fit's regularisers (a picklable factory, so a
    member can be fitted in another process)."""
    return DropoutVGG(
        dataclasses.replace(
            template,
            weight_regularizer=weight_regularizer,
            dropout_regularizer=dropout_regularizer,
        )
    )


def _member_key(key: str, member: int) -> str:
    """Member 0 keeps the fit's key (a single perception's), so growing an ensemble reuses it."""
    return key if member == 0 else settings_key(fit=key, member=member)


def _fit_members(config, stem: str, key: str, fits, frames, states, progress):
    """Fits (or reuses) each ensemble member (``fits[m]``, a ``MemberFit``), side by side in
    ``training_processes`` processes (``diagrams.experiments.vision.members``)."""
    output = Path(config.output_dir)
    places = [(_member_path(output, stem, m), _member_key(key, m)) for m in range(len(fits))]
    with stage("members"):
        return fit_members(
            fits,
            frames,
            states,
            places,
            config.training_processes,
            config.training_threads,
            config.reuse,
            progress,
        )


def _fit_controller(config: CartPoleVisionConfig, demonstrations, key: str, progress: bool):
    """The Bayesian MLP controller: the expert's force from the state observation."""
    settings = config.learner
    inputs = state_to_observation(demonstrations.states)
    return fit_or_reuse(
        Path(config.output_dir) / "controller.pt",
        key,
        config.reuse,
        lambda: train_bayesian_policy(
            BayesianMLPConfig(
                input_dim=inputs.shape[1],
                output_dim=1,
                hidden_sizes=tuple(settings.controller_hidden_sizes),
                init_dropout_p=settings.controller_init_dropout_p,
            ),
            inputs,
            demonstrations.controls,
            settings.controller_training,
            seed=config.training_seed,
            progress=progress,
            device=config.training_device,
        ),
    )


def _perception_key(config: CartPoleVisionConfig, demonstrations) -> str:
    """The fits' key: member 0 and the controller keep a single perception's, so growing an
    ensemble reuses them (the ensemble size is left out of the settings)."""
    settings = dataclasses.asdict(config.learner)
    del settings["ensemble_size"]
    threads = threads_per_member(config.training_processes, config.training_threads)
    return settings_key(
        data=data_key(config, demonstrations), perception=settings, member_threads=threads
    )


def refit_data(frames: list, states: list, replay: float | None, seed: int):
    """A refit's ``(frames, states)``: all of ``frames`` and ``states`` (lists of arrays, the
    round's visits last) with ``replay`` ``None``; else the last part and ``replay`` times its
    length drawn without replacement from the earlier parts (all of them if fewer), in their
    order (``PerceptionLearnerConfig.dagger_replay``)."""
    if replay is None or len(frames) == 1:
        return np.concatenate(frames), np.concatenate(states)
    earlier = sum(len(part) for part in frames[:-1])
    count = min(earlier, int(round(replay * len(frames[-1]))))
    chosen = np.sort(np.random.default_rng(seed).choice(earlier, size=count, replace=False))
    # Each earlier part's picks, taken from the part itself (no copy of every earlier frame).
    starts = np.cumsum([0] + [len(part) for part in frames[:-1]])
    picks = [
        chosen[(chosen >= a) & (chosen < b)] - a
        for a, b in zip(starts[:-1], starts[1:], strict=True)
    ]
    return (
        np.concatenate(
            [part[p] for part, p in zip(frames[:-1], picks, strict=True)] + [frames[-1]]
        ),
        np.concatenate(
            [part[p] for part, p in zip(states[:-1], picks, strict=True)] + [states[-1]]
        ),
    )


def _perception_refit(config: CartPoleVisionConfig, frames, states, members, controller, progress):
    """The perception rounds' refit: the round's rendered visits are added to ``frames`` and
    their states to ``states``, every member is fine-tuned in place (its image and state
    scaling kept) on what ``refit_data`` picks, and the composed policy is saved to
    ``policy.pt``."""
    settings = config.learner
    checkpoint = Path(config.output_dir) / "policy.pt"

    def refit(round_index: int, visits: dict, round_key: str):
        frames.append(visit_observations(config, visits))
        states.append(state_to_observation(visits["states"]))
        seed = config.training_seed + 1 + round_index
        round_frames, round_states = refit_data(frames, states, settings.dagger_replay, seed)
        refits = [
            MemberFit(member, settings.dagger_training, seed + 100 * index, config.training_device)
            for index, member in enumerate(members)
        ]
        stem = f"perception_round_{round_index}"
        members[:], round_summaries = _fit_members(
            config, stem, round_key, refits, round_frames, round_states, progress
        )
        composed = PerceptionControlPolicy(as_perception(members), controller)
        save_checkpoint(checkpoint, composed, {KEY_ENTRY: round_key})
        samples = len(round_states)
        return composed, checkpoint, _ensemble_summary(round_summaries), samples

    return refit


def fit_novelty(
    model: PerceptionControlPolicy, frames: list[np.ndarray], dims: int, rows: int
) -> dict:
    """The :class:`FeatureNovelty` (``"model"``) of ``model``'s trunk on its training stacks
    ``frames`` (the demonstrations' and every round's) and the fit's summary: at most ``rows``
    stacks, evenly spaced (consecutive ticks are near duplicates), through the trunk with its
    dropout off, as the fast scheme runs it."""
    observations = np.concatenate(frames)
    picked = observations[:: -(-len(observations) // rows)]
    parts = np.array_split(picked, -(-len(picked) // 1024))
    model.eval()
    with torch.inference_mode(), dropout_sampling(model.feature_dropout_layers(), False):
        features = torch.cat([model.features(torch.as_tensor(part)) for part in parts])
    novelty = FeatureNovelty.fit(features, dims)
    return {
        "model": novelty,
        "dims": dims,
        "rows": len(picked),
        "feature_dim": novelty.feature_dim,
        "mean_squared_residual": float(novelty.scale),
    }


def perception_stage(
    config: CartPoleVisionConfig,
    observations: np.ndarray,
    demonstrations,
    progress: bool,
) -> tuple[torch.nn.Module, Path, dict, list[dict]]:
    """Trains (or reuses) the perception learner (``PerceptionLearnerConfig``).

    With ``ensemble_size`` M > 1, M perceptions are fitted from seeds ``training_seed +
    100 m`` and each is refit in every round; the learner that drives the rounds uses the
    ``PerceptionEnsemble``. The rounds' keys include M.

    Returns the composed policy, its checkpoint (``policy.pt``), the summaries of the
    perception's and the controller's fits, and one summary per perception DAgger round.
    """
    settings = config.learner
    settings.validate()
    config.dagger.validate()
    keep = slice(None, None, config.training_subsample)
    frames = [observations]  # the kept ticks' stacks only (image_observations)
    states = [state_to_observation(demonstrations.states[keep])]
    size = int(settings.ensemble_size)
    key = _perception_key(config, demonstrations)
    template = vgg_config(config, settings.network, output_dim=states[0].shape[1])
    factory = functools.partial(_perception_network, template)
    fits = [
        MemberFit(
            factory, settings.training, config.training_seed + 100 * m, config.training_device
        )
        for m in range(size)
    ]
    with stage("perception"):
        members, summaries = _fit_members(
            config, "perception", key, fits, frames[0], states[0], progress
        )
    perception_summary = _ensemble_summary(summaries)
    with stage("controller"):
        controller, controller_summary = _fit_controller(config, demonstrations, key, progress)
    checkpoint = Path(config.output_dir) / "policy.pt"
    if size > 1:
        key = settings_key(fit=key, ensemble_size=size)
    model = PerceptionControlPolicy(as_perception(members), controller)
    save_checkpoint(checkpoint, model, {KEY_ENTRY: key})

    refit = _perception_refit(config, frames, states, members, controller, progress)
    with stage("dagger"):
        model, checkpoint, rounds = run_rounds(
            rounds_of(config),
            rollout_factory(config),
            settings.dagger_rounds,
            (model, checkpoint),
            key,
            "perception round",
            refit,
        )
    novelty = None
    if settings.novelty_dims:
        with stage("novelty"):
            novelty = fit_novelty(model, frames, settings.novelty_dims, settings.novelty_rows)
        model.set_novelty(novelty["model"])
        key = settings_key(
            rounds=load_checkpoint(checkpoint)[1][KEY_ENTRY],
            novelty_dims=settings.novelty_dims,
            rows=settings.novelty_rows,
        )
        save_checkpoint(checkpoint, model, {KEY_ENTRY: key})
    training = {
        "learner": "perception",
        "ensemble_size": size,
        "perception": perception_summary,
        "controller": controller_summary,
        "train_seconds": perception_summary["train_seconds"] + controller_summary["train_seconds"],
    }
    if novelty is not None:
        training["novelty"] = {key: value for key, value in novelty.items() if key != "model"}
    return model, checkpoint, training, rounds
