"""DAgger rounds (Ross, Gordon & Bagnell 2011): one loop for every learner.

Each round the current learner drives alone from the round's seeded starts (threshold ``inf``,
no disturbance); the rollout pool's ``relabel`` probe returns the states it visited and the
expert's labels for them; the learner-specific ``refit`` turns them into training data (the
camera learners render them first) and refits. A round's visits are saved with the round's
key (``diagrams.runtime.cache``), so a re-run reuses them.
"""

import dataclasses
import functools
import logging
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from diagrams.runtime.cache import ArtifactCache, settings_key
from diagrams.runtime.pool import RolloutPool, RolloutSpec
from diagrams.runtime.profile import stage

_LOG = logging.getLogger(__name__)

Refit = Callable[[int, dict, str], tuple]
"""``refit(round_index, visits, key) -> (model, checkpoint, summary, training_samples)``: ``key``
names the round's settings (for the refit's own artifacts)."""


@dataclasses.dataclass(frozen=True)
class Rounds:
    """Where and how the rounds' learner drives.

    Attributes:
        output_dir: The rounds' visits are saved here.
        seed: Seed of the rounds' starts (disjoint from the evaluation's).
        episodes: Learner episodes per round.
        duration: Their length (s).
        disturbance_time_range: ``t'`` window of the specs (nothing happens at ``t'``).
        workers: Rollout processes.
        reuse: Reuse a round's saved visits when its key matches.
        expert_labels: The expert labels every visited state (``labels``: a learner of the
            expert's controls needs them). ``False`` for a learner whose refit needs only the
            states (the camera job's perception learns the state itself): no label solves.
        frames: The visits carry the camera frame of every visited state (``frames``, from
            the rollout's own renders: the factory's rollouts must log their frames), so a
            camera learner's refit renders nothing again.
    """

    output_dir: Path
    seed: int
    episodes: int
    duration: float
    disturbance_time_range: tuple[float, float]
    workers: int
    reuse: bool = True
    expert_labels: bool = True
    frames: bool = False


def learner_visits(
    rounds: Rounds,
    factory: Callable[[str], object],
    checkpoint: Path,
    index: int,
    path: Path,
    key: str,
) -> dict[str, np.ndarray]:
    """One round's data: the learner drives alone, the expert labels what it visited.

    Saved to ``path`` (``states``, ``labels`` unless ``rounds.expert_labels`` is off,
    ``episodes``, ``success``) and reused when its
    key matches. ``factory(checkpoint)`` builds a worker's rollout (picklable).
    """
    return ArtifactCache(rounds.reuse).arrays(
        path, key, lambda: _drive(rounds, factory, checkpoint, index)
    )


def _drive(rounds: Rounds, factory, checkpoint: Path, index: int) -> dict[str, np.ndarray]:
    """Round ``index``'s learner-alone episodes, relabelled by the expert (if
    ``rounds.expert_labels``)."""
    probe = "relabel" if rounds.expert_labels else "trajectory"
    probes = (probe, "frames") if rounds.frames else (probe,)
    specs = [
        RolloutSpec(
            threshold=math.inf,
            seed_words=(rounds.seed, index, episode),
            disturbance=None,
            disturbance_time_range=tuple(rounds.disturbance_time_range),
            duration=rounds.duration,
            probes=probes,
        )
        for episode in range(rounds.episodes)
    ]
    with RolloutPool(functools.partial(factory, str(checkpoint)), rounds.workers) as pool:
        outcomes = pool.map(specs)
    visits = [o.probes[probe] for o in outcomes]
    data = {
        "states": np.concatenate([v["states"] for v in visits]),
        "episodes": np.concatenate(
            [np.full(len(v["states"]), episode) for episode, v in enumerate(visits)]
        ),
        "success": np.array([o.success for o in outcomes]),
    }
    if rounds.expert_labels:
        data["labels"] = np.concatenate([v["labels"] for v in visits])
    if rounds.frames:
        data["frames"] = np.concatenate([o.probes["frames"] for o in outcomes])
    return data


def _where(rounds: Rounds) -> dict:
    """The settings that change what the learner visits (not where files go or how many
    processes run them)."""
    return {
        "seed": rounds.seed,
        "episodes": rounds.episodes,
        "duration": rounds.duration,
        "disturbance_time_range": list(rounds.disturbance_time_range),
        "expert_labels": rounds.expert_labels,
        "frames": rounds.frames,
    }


def run_rounds(
    rounds: "Rounds",
    factory: Callable[[str], object],
    count: int,
    start: tuple,
    key: str,
    tag: str,
    refit: Refit,
) -> tuple:
    """``count`` DAgger rounds from ``start = (model, checkpoint)``.

    Args:
        rounds: Where and how the learner drives.
        factory: Builds a worker's rollout from a checkpoint path (picklable).
        count: How many rounds.
        start: The learner and its checkpoint before the first round.
        key: The key of what the learner so far depends on; each round's key chains it with
            ``"<tag> <index>"`` (``diagrams.runtime.cache.settings_key``).
        tag: The rounds' name in keys and files (``round`` files are ``dagger_round_i``).
        refit: The learner-specific refit.

    Returns:
        ``(model, checkpoint, summaries)``: one summary per round (the learner's success on
        the round's starts before the refit, the states added, the training samples, the
        refit's summary).
    """
    model, checkpoint = start
    stem = "dagger_round" if tag == "round" else tag.replace(" ", "_")
    summaries = []
    for round_index in range(count):
        key = settings_key(previous=key, round=f"{tag} {round_index}", where=_where(rounds))
        path = Path(rounds.output_dir) / f"{stem}_{round_index}.npz"
        with stage("round"), stage("drive"):
            visits = learner_visits(rounds, factory, checkpoint, round_index, path, key)
        success = float(np.mean(visits["success"]))
        _LOG.info(
            "%s %d: learner alone %.2f on its starts, %d states added",
            tag,
            round_index,
            success,
            len(visits["states"]),
        )
        with stage("round"), stage("refit"):
            model, checkpoint, summary, samples = refit(round_index, visits, key)
        summaries.append(
            {
                "round": round_index,
                "learner_success_rate_before_refit": success,
                "states_added": int(len(visits["states"])),
                "training_samples": int(samples),
                "training": summary,
            }
        )
    return model, checkpoint, summaries
