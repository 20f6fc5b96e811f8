"""Where the jobs' parallel work runs: local processes (the default) or a Ray cluster.

Every parallel stage of the project has one shape: a *worker* is built once per process from a
picklable ``make_worker()`` (a rollout diagram, an expert episode runner, a frame renderer) and
then called on many items; the results come back in the items' order. A backend turns
``make_worker`` and a count into a ``Runner`` with ``imap(items)`` and ``close()``:

- ``ProcessBackend``: ``multiprocessing`` workers (``forkserver`` unless told otherwise), or the
  calling process itself for one worker.
- ``RayBackend``: one Ray actor per worker (``diagrams.runtime.ray_backend``; ``pip install
  .[cluster]``). Files the worker reads (a policy checkpoint, a perception checkpoint) travel
  through Ray's object store as bytes, so the cluster's nodes need no shared storage.

Because every item carries its own seeds, results do not depend on the backend or the count.
``use_backend`` sets the backend of every later stage of this process (the jobs' ``--backend``
option calls it); ``run_ordered`` is the one call the stages make.
"""

import dataclasses
import multiprocessing
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Protocol

from tqdm import tqdm


class Runner(Protocol):
    """Built workers: ``imap`` maps items to results in order; ``close`` stops the workers."""

    def imap(self, items: Iterable) -> Iterator: ...

    def close(self) -> None: ...


class _LocalRunner:
    """One worker, in the calling process, built on first use."""

    def __init__(self, make_worker: Callable[[], Callable]) -> None:
        self._make_worker = make_worker
        self._worker = None

    def imap(self, items: Iterable) -> Iterator:
        if self._worker is None:
            self._worker = self._make_worker()
        return map(self._worker, items)

    def close(self) -> None:
        self._worker = None


_WORKER = None  # this process's worker (a ProcessBackend pool's)


def initialize_worker_process(make_worker: Callable[[], Callable]) -> None:
    """Builds this process's worker with torch on one thread (the workers share the cores)."""
    global _WORKER
    import torch

    torch.set_num_threads(1)
    _WORKER = make_worker()


def _call_worker(item):
    assert _WORKER is not None, "worker process not initialised"
    return _WORKER(item)


class _ProcessRunner:
    def __init__(self, make_worker: Callable[[], Callable], workers: int, method: str) -> None:
        context = multiprocessing.get_context(method)
        self._pool = context.Pool(workers, initialize_worker_process, (make_worker,))

    def imap(self, items: Iterable) -> Iterator:
        return self._pool.imap(_call_worker, list(items), chunksize=1)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool.join()
            self._pool = None


@dataclasses.dataclass(frozen=True)
class ProcessBackend:
    """Local worker processes; one worker runs in the calling process.

    Attributes:
        start_method: ``multiprocessing`` start method of the workers.
    """

    start_method: str = "forkserver"

    def start(
        self, make_worker: Callable[[], Callable], workers: int, start_method: str | None = None
    ) -> Runner:
        """``workers`` workers built by ``make_worker`` (a stage may ask for its own start
        method, e.g. ``spawn``)."""
        check_workers(workers)
        if workers == 1:
            return _LocalRunner(make_worker)
        return _ProcessRunner(make_worker, workers, start_method or self.start_method)


def check_workers(workers: int) -> None:
    """Raises ``ValueError`` unless ``workers`` is an int of at least 1."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")


BACKENDS = ("process", "ray")
"""The names ``make_backend`` (and the jobs' ``--backend``) accept."""

_CURRENT = ProcessBackend()


def make_backend(name: str, address: str | None = None):
    """The backend called ``name`` (``BACKENDS``); ``address`` is a Ray cluster's (``None``:
    a local Ray instance on this machine's cores)."""
    if name == "process":
        if address:
            raise ValueError("--address is for --backend ray; the process backend is local")
        return ProcessBackend()
    if name == "ray":
        from diagrams.runtime.ray_backend import RayBackend

        return RayBackend(address=address or None)
    raise ValueError(f"backend must be one of {BACKENDS}, got {name!r}")


def use_backend(backend) -> None:
    """Makes ``backend`` run every later parallel stage of this process."""
    global _CURRENT
    if not callable(getattr(backend, "start", None)):
        raise TypeError(f"a backend needs a start(make_worker, workers) method: {backend!r}")
    _CURRENT = backend


def current_backend():
    """The backend the stages use now (``ProcessBackend()`` unless ``use_backend`` changed it)."""
    return _CURRENT


def run_ordered(
    make_worker: Callable[[], Callable],
    items: Sequence,
    workers: int,
    description: str | None = None,
    start_method: str | None = None,
) -> list:
    """``[worker(item) for item in items]`` over ``workers`` workers of the current backend,
    each built once by ``make_worker``; with ``description``, a progress bar so labelled."""
    runner = current_backend().start(make_worker, workers, start_method)
    try:
        results = runner.imap(items)
        bar = tqdm(results, total=len(items), desc=description, disable=description is None)
        return list(bar)
    finally:
        runner.close()


@dataclasses.dataclass(frozen=True)
class CallEach:
    """A worker that is a plain picklable function (``make_worker`` for stateless stages)."""

    function: Callable

    def __call__(self) -> Callable:
        return self.function
