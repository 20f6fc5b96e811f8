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
run's weights).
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


def _fit_all(fits, frames, states, processes: int, threads: int, label) -> list:
    """``_run`` of every fit: in this process, or in workers reading memory-mapped files."""
    workers = min(processes, len(fits))
    if workers == 1:
        return run_ordered(
            CallEach(_run), [_Job(f, frames, states, threads) for f in fits], 1, label
        )
    with tempfile.TemporaryDirectory(prefix="members_") as folder:
        frames_file, states_file = Path(folder, "frames.npy"), Path(folder, "states.npy")
        np.save(frames_file, np.ascontiguousarray(frames))
        np.save(states_file, np.asarray(states))
        jobs = [_Job(f, str(frames_file), str(states_file), threads) for f in fits]
        return run_ordered(CallEach(_run), jobs, workers, label)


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
    """Each member's ``(network, summary)``: from ``places[m] = (path, key)`` where the key
    matches, else fitted (in up to ``processes`` processes) and saved there.

    Args:
        fits: The members' fits, all on ``frames`` and ``states``.
        frames: ``(S, *observation_shape)`` inputs.
        states: ``(S, features)`` targets.
        places: Each member's checkpoint path and key.
        processes: Members fitted at once (1: one after another on ``training_threads``).
        training_threads: Torch threads of a fit when ``processes`` is 1.
        reuse: Load a member whose checkpoint key matches.
        progress: A progress bar over the members being fitted.
    """
    found = [_cached(Path(path), key, reuse) for path, key in places]
    missing = [m for m, entry in enumerate(found) if entry is None]
    if missing:
        threads = threads_per_member(processes, training_threads)
        label = f"fit {len(missing)} perception member(s)" if progress else None
        fitted = _fit_all([fits[m] for m in missing], frames, states, processes, threads, label)
        for member, (network, summary) in zip(missing, fitted, strict=True):
            path, key = places[member]
            save_checkpoint(Path(path), network, {"summary": summary, KEY_ENTRY: key})
            found[member] = (network, summary)
    return [entry[0] for entry in found], [entry[1] for entry in found]
