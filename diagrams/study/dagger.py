"""DAgger rounds (Ross, Gordon & Bagnell 2011) for the camera learners: one loop for both.

Each round the current learner drives alone from the round's seeded starts (threshold ``inf``,
no object); the rollout pool's ``relabel`` probe returns the states it visited and the expert's
labels for them; the visited states are rendered and stacked like the training frames (no frame
may show the novel object); the learner-specific ``refit`` adds them to its data and refits.
A round's visits are saved with the round's stamp, so a re-run reuses them.
"""

import functools
import io
import logging
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pydrake.common.yaml import yaml_dump_typed

from diagrams.study.outputs import atomic_path
from diagrams.study.pool import RolloutPool, RolloutSpec
from diagrams.study.vision_config import CartPoleVisionConfig
from diagrams.tasks.cartpole_camera import render_frames, stack_frames

_LOG = logging.getLogger(__name__)

Refit = Callable[[int, dict, str], tuple]
"""``refit(round_index, visits, stamp) -> (model, checkpoint, summary, training_samples)``."""


def learner_visits(
    config: CartPoleVisionConfig,
    rollout_factory,
    checkpoint: Path,
    round_index: int,
    path: Path,
    stamp: str,
) -> dict[str, np.ndarray]:
    """One round's data: the learner drives alone, the expert labels what it visited.

    Saved to ``path`` (``states``, ``labels``, ``episodes``, ``success``) and reused when its
    stamp matches. ``rollout_factory(checkpoint, config_yaml)`` builds the worker's rollout.
    """
    if config.reuse and path.exists():
        with np.load(path, allow_pickle=False) as data:
            if str(data["stamp"]) == stamp:
                return {key: data[key] for key in ("states", "labels", "episodes", "success")}
    dagger = config.dagger
    specs = [
        RolloutSpec(
            threshold=math.inf,
            seed_words=(dagger.seed, round_index, episode),
            disturbance=None,
            disturbance_time_range=tuple(config.cem.disturbance_time_range),
            duration=dagger.duration,
            probes=("relabel",),
        )
        for episode in range(dagger.episodes)
    ]
    factory = functools.partial(rollout_factory, str(checkpoint), yaml_dump_typed(config))
    with RolloutPool(factory, config.workers) as pool:
        outcomes = pool.map(specs)
    visits = [o.probes["relabel"] for o in outcomes]
    data = {
        "states": np.concatenate([v["states"] for v in visits]),
        "labels": np.concatenate([v["labels"] for v in visits]),
        "episodes": np.concatenate(
            [np.full(len(v["states"]), index) for index, v in enumerate(visits)]
        ),
        "success": np.array([o.success for o in outcomes]),
    }
    buffer = io.BytesIO()
    np.savez_compressed(buffer, stamp=np.array(stamp), **data)
    with atomic_path(path) as temporary:
        temporary.write_bytes(buffer.getvalue())
    return data


def render_visits(config: CartPoleVisionConfig, visits: dict, progress: bool) -> np.ndarray:
    """The stacked observations of a round's visited states (no frame may show the object)."""
    camera = config.camera
    rendered = render_frames(
        visits["states"],
        camera,
        config.plant,
        check_labels=True,
        workers=config.workers,
        progress=progress,
    )
    if np.count_nonzero(rendered.novel_object_pixels != 0):
        raise RuntimeError("a DAgger frame shows the novel object")
    return stack_frames(rendered.frames, visits["episodes"], camera.frames, camera.frame_interval)


def run_rounds(
    config: CartPoleVisionConfig,
    rollout_factory,
    rounds: int,
    start: tuple,
    stamp: str,
    tag: str,
    refit: Refit,
) -> tuple:
    """``rounds`` DAgger rounds from ``start = (model, checkpoint)``.

    Args:
        config: The job's config (DAgger settings, output folder, workers).
        rollout_factory: Builds a worker's rollout from ``(checkpoint, config_yaml)``.
        rounds: How many.
        start: The learner and its checkpoint before the first round.
        stamp: What the learner so far depends on; each round appends ``"<tag>: <index>"``.
        tag: The rounds' name in stamps and files (``round`` files are ``dagger_round_i``).
        refit: The learner-specific refit.

    Returns:
        ``(model, checkpoint, summaries)``: one summary per round (the learner's success on
        the round's starts before the refit, the states added, the training samples, the
        refit's summary).
    """
    model, checkpoint = start
    output = Path(config.output_dir)
    stem = "dagger_round" if tag == "round" else tag.replace(" ", "_")
    summaries = []
    for round_index in range(rounds):
        stamp += f"{tag}: {round_index}\n"
        path = output / f"{stem}_{round_index}.npz"
        visits = learner_visits(config, rollout_factory, checkpoint, round_index, path, stamp)
        success = float(np.mean(visits["success"]))
        _LOG.info(
            "%s %d: learner alone %.2f on its starts, %d states added",
            tag,
            round_index,
            success,
            len(visits["states"]),
        )
        model, checkpoint, summary, samples = refit(round_index, visits, stamp)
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
