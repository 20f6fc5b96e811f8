"""load_checkpoint reads weights only: no arbitrary unpickling, and unreadable files are named.

Each hostile file is otherwise a complete, valid checkpoint, so the only thing that can make
loading fail is the refusal to unpickle what ``weights_only`` does not allow.
"""

from __future__ import annotations

import os
import pickle
import re
import shlex

import pytest
import torch

from systems.learning import BayesianMLP, CheckpointError, load_checkpoint, save_checkpoint


@pytest.fixture(autouse=True)
def _single_thread_and_seed() -> None:
    torch.set_num_threads(1)
    torch.manual_seed(20240611)


class Note:
    """A plain user class: picklable, but not on torch's weights-only allow-list."""

    def __init__(self, text: str) -> None:
        self.text = text


class TouchMarker:
    """Unpickling this runs a shell command that creates ``marker``."""

    def __init__(self, marker: os.PathLike[str]) -> None:
        self.marker = os.fspath(marker)

    def __reduce__(self):
        return (os.system, (f"touch {shlex.quote(self.marker)}",))


def _valid_payload(**extra) -> dict:
    model = BayesianMLP(3, 2, hidden_sizes=(8,))
    return {
        "format_version": 1,
        "model_config": model.model_config(),
        "state_dict": model.state_dict(),
        "extra": dict(extra),
    }


def _names(path) -> str:
    return re.escape(str(path))


def test_a_user_class_instance_in_the_payload_is_refused(tmp_path) -> None:
    path = tmp_path / "with_object.pt"
    torch.save(_valid_payload(note=Note("hello")), path)
    # The same payload without the object loads: the object is the only problem.
    plain = tmp_path / "plain.pt"
    torch.save(_valid_payload(note="hello"), plain)
    _, extra = load_checkpoint(plain)
    assert extra == {"note": "hello"}

    with pytest.raises(CheckpointError, match=_names(path) + r".*corrupt or unreadable"):
        load_checkpoint(path)


def test_a_reduce_payload_is_refused_and_never_executed(tmp_path) -> None:
    marker = tmp_path / "marker_created_by_unpickling"
    path = tmp_path / "hostile.pt"
    torch.save(_valid_payload(run=TouchMarker(marker)), path)
    assert not marker.exists()

    with pytest.raises(CheckpointError, match=_names(path)):
        load_checkpoint(path)
    assert not marker.exists()  # the command did not run

    # The file really is hostile: an unrestricted unpickle runs the command.
    torch.load(path, weights_only=False)
    assert marker.exists()


def test_a_raw_pickle_with_reduce_is_refused_and_never_executed(tmp_path) -> None:
    marker = tmp_path / "raw_marker"
    path = tmp_path / "raw.pkl"
    path.write_bytes(pickle.dumps(_valid_payload(run=TouchMarker(marker)), protocol=2))

    with pytest.raises(CheckpointError, match=_names(path)):
        load_checkpoint(path)
    assert not marker.exists()


@pytest.mark.parametrize("fraction", [0.0, 0.1, 0.5, 0.99])
def test_a_truncated_file_is_a_checkpoint_error_naming_it(tmp_path, fraction: float) -> None:
    good = tmp_path / "good.pt"
    save_checkpoint(good, BayesianMLP(3, 2, hidden_sizes=(8,)), {"seed": 1})
    data = good.read_bytes()
    path = tmp_path / f"cut_{int(fraction * 100)}.pt"
    path.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(CheckpointError, match=_names(path)):
        load_checkpoint(path)


@pytest.mark.parametrize(
    "text",
    ["format_version: 1\nstate_dict: {}\n", '{"format_version": 1}', "not a checkpoint"],
)
def test_a_plain_text_file_is_a_checkpoint_error_naming_it(tmp_path, text: str) -> None:
    path = tmp_path / "notes.txt"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(CheckpointError, match=_names(path) + r".*corrupt or unreadable"):
        load_checkpoint(path)
