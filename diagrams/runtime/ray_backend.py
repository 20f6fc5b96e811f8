"""The Ray backend of ``diagrams.runtime.backends``: one actor per worker, results in order.

A driver keeps one actor per worker for its whole life (torch on one thread; the imports paid
once). Each stage's runner has every actor build its worker once from the picklable
``make_worker`` (the same object the process backend hands its processes), serves items through
a ``ray.util.ActorPool``, whose ``map`` yields results in the items' order, and has the actors
drop the worker when the stage closes. Stages that are open at once (two rollout pools that
alternate) share the actors, so they never wait for CPUs held by each other. Every regular file
named by a string or path argument of ``make_worker`` (found through nested
``functools.partial``s: a policy checkpoint, a perception checkpoint) is read once, put into
Ray's object store as bytes and written to a temporary folder on the actor's node, so a cluster
needs no shared storage. ``ray`` is an optional dependency (``pip install .[cluster]``).
"""

import dataclasses
import functools
import itertools
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from diagrams.runtime.backends import check_workers


def _ray():
    try:
        import ray
    except ImportError as error:
        raise ImportError(
            "--backend ray needs Ray: pip install '.[cluster]' (ray is pinned in requirements.lock)"
        ) from error
    return ray


@dataclasses.dataclass(frozen=True)
class ShippedFile:
    """A file's bytes in Ray's object store, standing in for its path in ``make_worker``."""

    reference: object  # ray.ObjectRef of the bytes
    name: str
    as_path: bool  # the argument was a Path (else a str)

    def materialise(self, folder: Path):
        ray = _ray()
        path = folder / self.name
        path.write_bytes(ray.get(self.reference))
        return path if self.as_path else str(path)


def _map_arguments(value, replace: Callable):
    """``value`` with ``replace`` applied to every argument of every nested partial."""
    if isinstance(value, functools.partial):
        return functools.partial(
            _map_arguments(value.func, replace),
            *(_map_arguments(argument, replace) for argument in value.args),
            **{key: _map_arguments(item, replace) for key, item in value.keywords.items()},
        )
    return replace(value)


def ship_files(make_worker: Callable) -> Callable:
    """``make_worker`` with each existing file argument replaced by a ``ShippedFile``."""
    ray = _ray()
    shipped: dict[str, ShippedFile] = {}

    def replace(value):
        if isinstance(value, str | Path) and len(str(value)) < 4096 and os.path.isfile(value):
            key = os.path.realpath(value)
            if key not in shipped:
                name = f"{len(shipped)}_{Path(value).name}"
                data = Path(value).read_bytes()
                shipped[key] = ShippedFile(ray.put(data), name, isinstance(value, Path))
            return dataclasses.replace(shipped[key], as_path=isinstance(value, Path))
        return value

    return _map_arguments(make_worker, replace)


class _Host:
    """An actor's body: holds the workers of the runners that use it, by runner number."""

    def __init__(self) -> None:
        import torch

        torch.set_num_threads(1)
        self._folder = Path(tempfile.mkdtemp(prefix="safe_mpc_ray_"))
        self._workers: dict[int, Callable] = {}

    def build(self, number: int, make_worker: Callable) -> None:
        """Materialises ``make_worker``'s shipped files here and builds its worker."""
        folder = self._folder / str(number)
        folder.mkdir()

        def replace(value):
            return value.materialise(folder) if isinstance(value, ShippedFile) else value

        self._workers[number] = _map_arguments(make_worker, replace)()

    def run(self, number: int, item):
        return self._workers[number](item)

    def release(self, number: int) -> None:
        self._workers.pop(number, None)
        shutil.rmtree(self._folder / str(number), ignore_errors=True)


_HOSTS: list = []  # this driver's actors, shared by its runners (their maps never overlap)
_RUNNERS = itertools.count()


def _hosts(count: int, cpus: float) -> list:
    """The first ``count`` hosts, started as needed; refuses more than the cluster holds."""
    ray = _ray()
    available = ray.cluster_resources().get("CPU", 0.0)
    if count * cpus > available:
        raise ValueError(
            f"workers: {count} Ray workers of {cpus} CPU each need {count * cpus:g} CPUs; "
            f"the cluster has {available:g}"
        )
    host_class = ray.remote(num_cpus=cpus)(_Host)
    while len(_HOSTS) < count:
        _HOSTS.append(host_class.remote())
    return _HOSTS[:count]


class _RayRunner:
    def __init__(self, make_worker: Callable, workers: int, cpus: float) -> None:
        ray = _ray()
        from ray.util import ActorPool

        self._number = next(_RUNNERS)
        self._hosts = _hosts(workers, cpus)
        shipped = ship_files(make_worker)
        ray.get([host.build.remote(self._number, shipped) for host in self._hosts])
        self._pool = ActorPool(self._hosts)

    def imap(self, items: Iterable) -> Iterator:
        number = self._number
        return self._pool.map(lambda host, item: host.run.remote(number, item), list(items))

    def close(self) -> None:
        if self._hosts:
            ray = _ray()
            ray.get([host.release.remote(self._number) for host in self._hosts])
            self._hosts = []


@dataclasses.dataclass(frozen=True)
class RayBackend:
    """Workers as Ray actors.

    Attributes:
        address: A running cluster's address (``ray.init(address=...)``, e.g. ``auto`` or
            ``ray://head:10001``); ``None`` starts a local instance with this machine's cores
            unless Ray is already initialised in this process.
        ship_code: Send the ``diagrams`` and ``systems`` packages to the cluster with the job
            (Ray's ``runtime_env`` ``py_modules``) when connecting to ``address``, for nodes
            where the project is not installed.
        cpus_per_worker: CPUs Ray reserves for each worker's actor.
    """

    address: str | None = None
    ship_code: bool = True
    cpus_per_worker: float = 1.0

    def connect(self) -> None:
        """Initialises Ray once per process (nothing if it already is)."""
        ray = _ray()
        if ray.is_initialized():
            return
        if self.address is None:
            ray.init(include_dashboard=False, log_to_driver=False)
            return
        runtime_env = None
        if self.ship_code:
            import diagrams
            import systems

            runtime_env = {"py_modules": [diagrams, systems]}
        ray.init(address=self.address, runtime_env=runtime_env, log_to_driver=False)

    def start(self, make_worker: Callable, workers: int, start_method: str | None = None):
        """``workers`` actors, each building its worker with ``make_worker`` (the start method
        is the process backend's concern and is ignored)."""
        check_workers(workers)
        self.connect()
        return _RayRunner(make_worker, workers, self.cpus_per_worker)
