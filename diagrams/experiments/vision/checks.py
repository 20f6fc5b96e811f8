"""The camera job's checks of the switching signal: AUROC of the uncertainty before vs after a
novel object appears (with object-free twins), uncertainty against object size, and their
figures."""

import logging
import math
from pathlib import Path

import numpy as np

from diagrams.algorithms.statistics import auroc
from diagrams.disturbances import NovelObjectFamily
from diagrams.experiments.vision.config import CartPoleVisionConfig
from diagrams.experiments.vision.frames import render_frames
from diagrams.runtime.outputs import (
    save_figure,
)
from diagrams.runtime.pool import RolloutOutcome, RolloutPool, RolloutSpec, rollout_draws
from diagrams.tasks.cartpole import CartPoleTask

_LOG = logging.getLogger(__name__)


def _traces_specs(config: CartPoleVisionConfig, with_objects: bool) -> list[RolloutSpec]:
    checks = config.checks
    return [
        RolloutSpec(
            threshold=math.inf,
            seed_words=(checks.seed, 31, run),  # object and twin share start, t' and masks
            disturbance=NovelObjectFamily(config.novel_objects) if with_objects else None,
            disturbance_time_range=tuple(config.cem.disturbance_time_range),
            duration=config.cem.duration,
            uncertainty_window=checks.uncertainty_window,
            probes=("uncertainty_trace",),
        )
        for run in range(checks.auroc_runs)
    ]


def uncertainty_separation(
    pool: RolloutPool, config: CartPoleVisionConfig, label: str
) -> tuple[dict, list[RolloutOutcome], list[RolloutOutcome]]:
    """AUROC of the switching uncertainty: object-free twins (negatives) vs after ``t'``.

    Each run with an object has an object-free twin (same start, ``t'``, masks). Negatives
    are every tick of the twins; positives the ticks in ``[t', t' + window)`` of the object
    runs. ``before_vs_after`` uses the object runs' own ticks before ``t'`` as negatives.
    The learner drives throughout (no hand-over).
    """
    window = config.checks.uncertainty_window
    objects = pool.map(_traces_specs(config, True))
    twins = pool.map(_traces_specs(config, False))
    negatives, positives, before = [], [], []
    for run, twin in zip(objects, twins, strict=True):
        times, total = np.asarray(run.uncertainty_trace).T
        positives.append(
            total[(times >= run.disturbance_time) & (times < run.disturbance_time + window)]
        )
        before.append(total[times < run.disturbance_time])
        negatives.append(np.asarray(twin.uncertainty_trace)[:, 1])
    negatives, positives, before = (
        np.nan_to_num(np.concatenate(v), posinf=1e12) for v in (negatives, positives, before)
    )
    return (
        {
            "scheme": label,
            "runs": len(objects),
            "auroc": auroc(negatives, positives),
            "auroc_before_vs_after": auroc(before, positives),
            "median_without_object": float(np.median(negatives)),
            "median_after_object": float(np.median(positives)),
        },
        objects,
        twins,
    )


def size_relation(outcomes: list[RolloutOutcome]) -> dict:
    """Mean uncertainty after ``t'`` against object size (learner-only rollouts)."""
    sizes = np.array([o.object_size for o in outcomes])
    means = np.array([o.mean_uncertainty_after for o in outcomes])
    keep = np.isfinite(sizes) & np.isfinite(means)
    sizes, means = sizes[keep], means[keep]
    ranks = np.argsort(np.argsort(sizes)), np.argsort(np.argsort(means))
    spearman = float(np.corrcoef(*ranks)[0, 1]) if len(sizes) > 2 else math.nan
    edges = np.quantile(sizes, [0.0, 1 / 3, 2 / 3, 1.0]) if len(sizes) else np.zeros(4)
    bins = []
    for low, high in zip(edges[:-1], edges[1:], strict=True):
        inside = (sizes >= low) & (sizes <= high)
        bins.append(
            {
                "size_range_m": [float(low), float(high)],
                "median_uncertainty": float(np.median(means[inside])) if inside.any() else None,
            }
        )
    return {
        "spearman_size_vs_uncertainty": spearman,
        "by_size_tercile": bins,
        "sizes_m": sizes.tolist(),
        "mean_uncertainty_after": means.tolist(),
    }


_UNITS = {"state": "label std^2", "novelty": "training mean", "control": "N^2"}
"""The unit of each ``PolicyConfig.uncertainty_of``'s values."""


def threshold_unit(config: CartPoleVisionConfig) -> str:
    """The unit of the compared uncertainty (and so of the thresholds)."""
    return _UNITS[config.policy.uncertainty_of]


def uncertainty_label(config: CartPoleVisionConfig) -> str:
    """What the switch compares, with its unit (for figures and the report)."""
    source = config.policy.uncertainty_of
    if source == "novelty":
        return f"trunk feature novelty [{threshold_unit(config)}]"
    quantity = "state" if source == "state" else "force"
    return f"{quantity} {config.switch.uncertainty} variance [{threshold_unit(config)}]"


def plot_size(relation: dict, path: Path, label: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 4))
    axis.scatter(relation["sizes_m"], relation["mean_uncertainty_after"], s=12)
    axis.set_yscale("log")
    axis.set_xlabel("novel object size [m]")
    axis.set_ylabel(f"mean {label}, 1 s after t'", fontsize=8)
    axis.set_title(f"Spearman rho = {relation['spearman_size_vs_uncertainty']:.2f}")
    figure.tight_layout()
    save_figure(figure, path)


def plot_auroc(object_runs: list[RolloutOutcome], path: Path, scheme: str, label: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(7, 4))
    for run in object_runs[:6]:
        times, total = np.asarray(run.uncertainty_trace).T
        line = axis.semilogy(times - run.disturbance_time, total, lw=1)[0]
        line.set_label(f"object {run.object_size:.2f} m")
    axis.axvline(0.0, color="k", ls=":")
    axis.set_xlabel("time since the object appeared [s]")
    axis.set_ylabel(label, fontsize=8)
    axis.set_title(f"Learner-only runs ({scheme} sampling)")
    axis.legend(fontsize=7)
    figure.tight_layout()
    save_figure(figure, path)


def plot_frames(config: CartPoleVisionConfig, states: np.ndarray, path: Path) -> None:
    """What the network sees: one frame stack without and with a drawn novel object."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    _, appears, _ = rollout_draws(CartPoleTask(config.plant), _traces_specs(config, True)[0])
    novel_object = appears.spec
    frames = config.camera.frames
    stacks = [
        render_frames(states, config.camera, config.plant, False, progress=False, **extra).frames
        for extra in ({}, {"novel_object": novel_object})
    ]
    figure, axes = plt.subplots(2, frames, figsize=(3 * frames, 3.2), squeeze=False)
    for row, (stack, name) in enumerate(zip(stacks, ("no object", "novel object"), strict=True)):
        for column in range(frames):
            axes[row, column].imshow(stack[column], cmap="gray", vmin=0, vmax=1)
            ticks = (column - frames + 1) * config.camera.frame_interval
            axes[row, column].set_title(f"{name}, tick {ticks:+d}", fontsize=8)
            axes[row, column].axis("off")
    figure.tight_layout()
    save_figure(figure, path)
