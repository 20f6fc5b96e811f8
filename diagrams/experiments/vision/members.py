"""The perception ensemble's members fitted side by side, each on one torch thread.

On this project's two cores a camera fit on two torch threads runs about 1.5 times as fast as
on one (``safe-mpc-benchmark --sections vision_training``: ``vision_train_step_two_threads_
speedup``), so two members fitted at once, one thread each, do about a third more work per
second than one member after another on both threads. The members are independent fits
(their own seeds), so they may run in any order and place: ``fit_members`` runs the ones the
cache lacks in ``processes`` worker processes (``diagrams.runtime.backends``), the frames and
states handed over as memory-mapped ``.npy`` files instead of one pickled copy per member.
With ``processes > 1`` every member fits on one thread, wherever it runs, so a member's
weights do not depend on how many others were fitted with it (a resumed run gives a fresh
run's weights). ``fit_side_by_side`` runs any such fits, each on its own data (the camera job
fits the perception's members and the controller at once).
"""

import dataclasses
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from diagrams.experiments.vision.learners import fitted
from diagrams.runtime.backends import CallEach, run_ordered
from diagrams.runtime.cache import KEY_ENTRY
from systems.learning import TrainingConfig, train_bayesian_policy
from systems.learning.checkpoints import load_checkpoint, save_checkpoint


@dataclasses.dataclass(frozen=True)
class MemberFit:
    """One member's fit, picklable: ``model`` is what ``train_bayesian_policy`` takes (a
    picklable factory, or a ``NormalizedPolicy`` to fine-tune)."""

    model: Any
    training: TrainingConfig
    seed: int
    device: str


@dataclasses.dataclass(frozen=True)
class _Job:
    """A fit and its data: arrays in this process, ``.npy`` paths for a worker."""

    fit: MemberFit
    frames: np.ndarray | str
    states: np.ndarray | str
    threads: int


def threads_per_member(processes: int, training_threads: int) -> int:
    """The torch threads each member fits on: one when members fit side by side."""
    return 1 if processes > 1 else training_threads


def _run(job: _Job) -> tuple[torch.nn.Module, dict]:
    """A member's fit on ``job.threads`` threads: ``(network, summary)``."""
    frames, states = job.frames, job.states
    if isinstance(frames, str):
        frames, states = np.load(frames, mmap_mode="r"), np.load(states)
    threads = torch.get_num_threads()
    torch.set_num_threads(job.threads)
    fit = job.fit
    try:
        model, extra = fitted(
            lambda: train_bayesian_policy(
                fit.model, frames, states, fit.training, fit.seed, progress=False, device=fit.device
            ),
            None,
        )
    finally:
        torch.set_num_threads(threads)
    return model, extra["summary"]


def _cached(path: Path, key: str, reuse: bool) -> tuple[torch.nn.Module, dict] | None:
    """The member saved at ``path`` if its key is ``key`` (and ``reuse``)."""
    if not (reuse and path.exists()):
        return None
    model, extra = load_checkpoint(path)
    return (model, extra["summary"]) if extra.get(KEY_ENTRY) == key else None


@dataclasses.dataclass(frozen=True)
class FitPlace:
    """A fit with its own data and checkpoint: ``inputs`` -> ``targets``, saved at ``path``
    under ``key`` (``fit_side_by_side``)."""

    fit: MemberFit
    inputs: np.ndarray
    targets: np.ndarray
    path: Path
    key: str


def _fit_all(places: Sequence[FitPlace], processes: int, threads: int, label) -> list:
    """``_run`` of every fit: in this process, or in workers reading memory-mapped files
    (each distinct array written once)."""
    workers = min(processes, len(places))
    if workers == 1:
        jobs = [_Job(p.fit, p.inputs, p.targets, threads) for p in places]
        return run_ordered(CallEach(_run), jobs, 1, label)
    with tempfile.TemporaryDirectory(prefix="members_") as folder:
        files: dict[int, str] = {}

        def file_of(array: np.ndarray) -> str:
            if id(array) not in files:
                files[id(array)] = str(Path(folder, f"array_{len(files)}.npy"))
                np.save(files[id(array)], np.ascontiguousarray(array))
            return files[id(array)]

        jobs = [_Job(p.fit, file_of(p.inputs), file_of(p.targets), threads) for p in places]
        return run_ordered(CallEach(_run), jobs, workers, label)


def fit_side_by_side(
    places: Sequence[FitPlace],
    processes: int,
    training_threads: int,
    reuse: bool = True,
    label: str | None = None,
) -> tuple[list[torch.nn.Module], list[dict]]:
    """Each place's ``(network, summary)``: from its checkpoint where the key matches, else
    fitted (in up to ``processes`` processes, one thread each when more than one) and saved
    there.

    Args:
        places: The fits, each with its data and checkpoint.
        processes: Fits run at once (1: one after another on ``training_threads``).
        training_threads: Torch threads of a fit when ``processes`` is 1.
        reuse: Load a fit whose checkpoint key matches.
        label: A progress bar's label over the fits being run (``None``: no bar).
    """
    found = [_cached(Path(place.path), place.key, reuse) for place in places]
    missing = [m for m, entry in enumerate(found) if entry is None]
    if missing:
        threads = threads_per_member(processes, training_threads)
        fitted = _fit_all([places[m] for m in missing], processes, threads, label)
        for member, (network, summary) in zip(missing, fitted, strict=True):
            place = places[member]
            save_checkpoint(Path(place.path), network, {"summary": summary, KEY_ENTRY: place.key})
            found[member] = (network, summary)
    return [entry[0] for entry in found], [entry[1] for entry in found]


def fit_members(
    fits: Sequence[MemberFit],
    frames: np.ndarray,
    states: np.ndarray,
    places: Sequence[tuple[Path, str]],
    processes: int,
    training_threads: int,
    reuse: bool = True,
    progress: bool = True,
) -> tuple[list[torch.nn.Module], list[dict]]:
    """Each member's ``(network, summary)``: ``fit_side_by_side`` of ``fits``, all on
    ``frames`` and ``states``, member ``m`` kept at ``places[m] = (path, key)``."""
    label = f"fit {len(fits)} perception member(s)" if progress else None
    return fit_side_by_side(
        [
            FitPlace(fit, frames, states, Path(path), key)
            for fit, (path, key) in zip(fits, places, strict=True)
        ],
        processes,
        training_threads,
        reuse,
        label,
    )
