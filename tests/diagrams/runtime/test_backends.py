"""Where the parallel stages run: local processes and Ray actors give the same results, in
order; files a worker reads reach Ray actors as bytes; the jobs' --backend ray reproduces the
process pool's metrics.json byte for byte (a local Ray instance with 2 CPUs, loopback only)."""

import functools
import hashlib
import os
import sys
from pathlib import Path

import pytest

from diagrams.runtime.backends import (
    CallEach,
    ProcessBackend,
    current_backend,
    make_backend,
    run_ordered,
    use_backend,
)
from diagrams.runtime.pool import RolloutPool, RolloutSpec
from tests.diagrams.runtime.test_pool import CountingWorker, _no_diagram

ray = pytest.importorskip("ray")


def _square_with_pid(value: int) -> tuple[int, int]:
    return value * value, os.getpid()


class FileReader:
    """A worker that reads the file it was built with: ``(path it read, bytes + item)``."""

    def __init__(self, path: str, suffix: Path) -> None:
        self.path, self.suffix = path, suffix

    def __call__(self, item: bytes) -> tuple[str, bytes, bytes]:
        return self.path, Path(self.path).read_bytes() + item, self.suffix.read_bytes()


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray instance with 2 CPUs; the process backend is restored afterwards. The test
    modules are not installed, so their workers travel by value."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    for module in (sys.modules[__name__], sys.modules[CountingWorker.__module__]):
        ray.cloudpickle.register_pickle_by_value(module)
    try:
        yield make_backend("ray")
    finally:
        use_backend(ProcessBackend())
        ray.shutdown()


@pytest.fixture(autouse=True)
def restore_backend():
    yield
    use_backend(ProcessBackend())


@pytest.mark.parametrize("workers", [1, 2])
def test_process_backend_keeps_order_and_uses_worker_processes(workers):
    items = list(range(12))
    results = run_ordered(CallEach(_square_with_pid), items, workers)
    assert [value for value, _ in results] == [i * i for i in items]
    pids = {pid for _, pid in results}
    assert (pids == {os.getpid()}) if workers == 1 else (os.getpid() not in pids)


def test_backend_names_are_checked():
    with pytest.raises(ValueError, match="backend must be one of"):
        make_backend("dask")
    with pytest.raises(ValueError, match="--address is for --backend ray"):
        make_backend("process", "auto")
    with pytest.raises(ValueError, match="workers must be an integer >= 1"):
        run_ordered(CallEach(_square_with_pid), [1], 0)


def test_ray_workers_keep_order_and_run_in_actors(local_ray):
    use_backend(local_ray)
    results = run_ordered(CallEach(_square_with_pid), list(range(20)), 2)
    assert [value for value, _ in results] == [i * i for i in range(20)]
    assert os.getpid() not in {pid for _, pid in results}


def test_ray_actors_read_shipped_copies_of_the_files(local_ray, tmp_path):
    checkpoint, other = tmp_path / "policy.pt", tmp_path / "other.bin"
    checkpoint.write_bytes(b"weights")
    other.write_bytes(b"second")
    runner = local_ray.start(functools.partial(FileReader, str(checkpoint), other), 2)
    try:
        results = list(runner.imap([b"-a", b"-b", b"-c"]))
    finally:
        runner.close()
    assert [data for _, data, _ in results] == [b"weights-a", b"weights-b", b"weights-c"]
    assert {suffix for _, _, suffix in results} == {b"second"}
    assert all(path != str(checkpoint) for path, _, _ in results)  # a copy on the actor's node


def test_a_too_large_ray_pool_is_refused_by_name(local_ray):
    with pytest.raises(ValueError, match="workers: 3 Ray workers"):
        local_ray.start(CallEach(_square_with_pid), 3)


def test_rollout_pool_on_ray_runs_equal_specs_once_in_order(local_ray):
    specs = [RolloutSpec(t, (7, k), None, (0.2, 1.0), 4.0) for t, k in [(3, 0), (5, 1), (3, 0)]]
    with RolloutPool(_no_diagram, 2, worker=CountingWorker, backend=local_ray) as pool:
        outcomes = pool.map(specs)
    assert [(o.threshold, o.reward) for o in outcomes] == [(3, 7.0), (5, 8.0), (3, 7.0)]
    assert outcomes[2] is outcomes[0]
    assert current_backend() == ProcessBackend()  # an explicit backend changes no default


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_main_job_on_ray_writes_the_process_pools_metrics_byte_for_byte(
    local_ray, tiny_state_run, tmp_path
):
    from diagrams.experiments import cartpole_state

    process_output, _ = tiny_state_run
    output = tmp_path / "ray"
    arguments = ["--config_name", "tiny", "--output", str(output), "--quiet", "--workers", "2"]
    cartpole_state.main([*arguments, "--backend", "ray"])
    assert isinstance(current_backend(), type(local_ray))
    assert _sha(output / "metrics.json") == _sha(process_output / "metrics.json")
