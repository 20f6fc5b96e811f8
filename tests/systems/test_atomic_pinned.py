"""The atomic writer's file mode and the checkpoint's directory fsync.

``os.fsync`` and ``os.replace`` are wrapped only to record the calls (each still runs), so the
order "rename, then fsync the folder" is observed on real files.
"""

import os
import stat

import pytest
import torch

from systems.atomic import atomic_path
from systems.learning import BayesianMLP, load_checkpoint, save_checkpoint


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_written_files_get_the_usual_mode_not_mkstemps_0600(tmp_path):
    """``mkstemp`` creates its temporary 0600; the file put in place has the mode a plain
    ``open`` gives: ``0666`` less the umask (0644 under the usual 022)."""
    expected = 0o666 & ~_umask()
    if expected == 0o600:
        pytest.skip("this umask makes the usual mode 0600 itself")
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    assert _mode(plain) == expected
    target = tmp_path / "written.txt"
    with atomic_path(target) as temporary:
        assert _mode(temporary) == 0o600  # what the writer starts from
        temporary.write_text("payload")
    assert target.read_text() == "payload"
    assert _mode(target) == expected
    checkpoint = tmp_path / "policy.pt"
    save_checkpoint(checkpoint, BayesianMLP(3, 1, hidden_sizes=(4,)))
    assert _mode(checkpoint) == expected


def test_a_checkpoint_save_fsyncs_its_folder_after_the_rename(tmp_path, monkeypatch):
    """After the temporary file is renamed onto the checkpoint, the checkpoint's folder is
    fsynced (through a descriptor on that folder), so the new directory entry survives a
    crash."""
    torch.manual_seed(0)
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    path = folder / "policy.pt"
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        info = os.fstat(fd)
        events.append(("fsync", stat.S_ISDIR(info.st_mode), (info.st_dev, info.st_ino)))
        return real_fsync(fd)

    def replace(source, target, *args, **kwargs):
        events.append(("replace", os.fspath(target)))
        return real_replace(source, target, *args, **kwargs)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    save_checkpoint(path, BayesianMLP(3, 1, hidden_sizes=(4,)), extra={"epoch": 3})
    monkeypatch.undo()

    renames = [i for i, event in enumerate(events) if event == ("replace", os.fspath(path))]
    assert len(renames) == 1
    info = os.stat(folder)
    folder_id = (info.st_dev, info.st_ino)
    folder_syncs = [i for i, event in enumerate(events) if event == ("fsync", True, folder_id)]
    assert folder_syncs and max(folder_syncs) > renames[0]
    # The file itself was fsynced before it was renamed into place.
    assert any(event[0] == "fsync" and not event[1] for event in events[: renames[0]])
    _, extra = load_checkpoint(path)
    assert extra == {"epoch": 3}
