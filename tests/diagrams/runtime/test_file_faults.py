"""Files a run reads back (policy checkpoints, demonstration and array caches, CEM states):
truncated, garbage, empty and wrong-type files give an error naming the file, nothing is ever
unpickled; a write that fails (a full disk, a failing rename) leaves no half-written file and
the previous file untouched."""

import errno
import io
import json
import os
import shlex

import numpy as np
import pytest

from diagrams.algorithms.cem import _load_state
from diagrams.imitation.demonstrations import load_demonstrations
from diagrams.runtime.cache import ArtifactCache
from diagrams.runtime.outputs import write_json
from systems.atomic import UnreadableFileError
from systems.learning import BayesianMLP, CheckpointError, load_checkpoint, save_checkpoint


class TouchMarker:
    """Unpickling this creates ``marker``."""

    def __init__(self, marker) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {shlex.quote(self.marker)}",))


def _valid_npz(key: str = "k") -> bytes:
    buffer = io.BytesIO()
    np.savez_compressed(buffer, cache_key=np.array(key), values=np.arange(5.0))
    return buffer.getvalue()


def _pickled_npz(marker) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, cache_key=np.array("k"), values=np.array([TouchMarker(marker)], dtype=object))
    return buffer.getvalue()


def _checkpoint_bytes(tmp_path) -> bytes:
    path = tmp_path / "source.pt"
    save_checkpoint(path, BayesianMLP(5, 1, hidden_sizes=(8,)))
    return path.read_bytes()


def _read_arrays(path):
    return ArtifactCache().arrays(path, "k", lambda: pytest.fail("recomputed instead of refusing"))


def _read_cem(path):
    return _load_state(path, "k", 1.0, 0.5)


def _faults(valid: bytes, wrong_type: bytes) -> dict[str, bytes]:
    return {
        "truncated": valid[: len(valid) // 2],
        "garbage": np.random.default_rng(0).bytes(2048),
        "empty": b"",
        "wrong_type": wrong_type,
    }


CEM_STATE = json.dumps({"cache_key": "k", "mu": 1.0, "sigma": 0.5, "episodes": []}).encode()


@pytest.mark.parametrize("fault", ["truncated", "garbage", "empty", "wrong_type"])
@pytest.mark.parametrize("kind", ["arrays", "demonstrations", "cem_state", "checkpoint"])
def test_a_damaged_file_is_an_error_naming_it(kind, fault, tmp_path):
    readers = {
        "arrays": (_read_arrays, _valid_npz(), CEM_STATE, UnreadableFileError),
        "demonstrations": (load_demonstrations, _valid_npz(), CEM_STATE, UnreadableFileError),
        "cem_state": (
            _read_cem,
            CEM_STATE,
            b'{"cache_key": "k", "mu": "high"}',
            UnreadableFileError,
        ),
        "checkpoint": (load_checkpoint, _checkpoint_bytes(tmp_path), _valid_npz(), CheckpointError),
    }
    read, valid, wrong_type, error = readers[kind]
    path = tmp_path / f"{kind}.file"
    path.write_bytes(_faults(valid, wrong_type)[fault])
    with pytest.raises(error, match=str(path).replace(".", r"\.")):
        read(path)


@pytest.mark.parametrize("read", [_read_arrays, load_demonstrations])
def test_an_object_array_is_refused_and_never_unpickled(read, tmp_path):
    marker = tmp_path / "ran"
    path = tmp_path / "objects.npz"
    path.write_bytes(_pickled_npz(marker))
    with pytest.raises(UnreadableFileError, match="objects.npz"):
        read(path)
    assert not marker.exists()


def test_a_cem_state_with_another_key_is_ignored_not_refused(tmp_path):
    path = tmp_path / "cem.json"
    path.write_text(json.dumps({"cache_key": "other", "mu": "anything"}))
    assert _read_cem(path)["mu"] == 1.0  # a fresh state: another run's file is not an error


def _fail(error_number: int):
    def raiser(*args, **kwargs):
        raise OSError(error_number, os.strerror(error_number))

    return raiser


WRITERS = {
    "metrics": lambda path: write_json(path, {"a": 2}),
    "checkpoint": lambda path: save_checkpoint(path, BayesianMLP(5, 1, hidden_sizes=(8,))),
    "arrays": lambda path: ArtifactCache(reuse=False).arrays(path, "k", lambda: {"v": np.ones(3)}),
}


@pytest.mark.parametrize("failing", ["fsync", "replace"])
@pytest.mark.parametrize("writer", sorted(WRITERS))
def test_a_failing_write_leaves_the_old_file_and_no_partial_one(
    writer, failing, tmp_path, monkeypatch
):
    path = tmp_path / "out.file"
    path.write_bytes(b"previous")
    error = errno.ENOSPC if failing == "fsync" else errno.EXDEV
    monkeypatch.setattr(os, failing, _fail(error))
    with pytest.raises((OSError, CheckpointError)):
        WRITERS[writer](path)
    monkeypatch.undo()
    assert path.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.file"]


def test_a_killed_writers_temporaries_are_swept_before_a_resume(tmp_path):
    from systems.atomic import remove_stale_temporaries

    (tmp_path / "seeds" / "1").mkdir(parents=True)
    stale = [tmp_path / ".metrics.json.ab12cd_9", tmp_path / "seeds" / "1" / ".policy.pt.zzzzzzzz"]
    kept = [tmp_path / ".gitignore", tmp_path / "metrics.json", tmp_path / ".notes.txt.old"]
    for path in stale + kept:
        path.write_text("x")
    assert sorted(remove_stale_temporaries(tmp_path)) == sorted(stale)
    assert all(p.exists() for p in kept) and not any(p.exists() for p in stale)
