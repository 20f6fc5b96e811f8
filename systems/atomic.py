"""The project's one atomic writer: a file appears whole or not at all.

``atomic_path`` yields a temporary file in the destination's folder; when the block succeeds the
file is fsynced and renamed into place, and on any exception it is removed and an existing file
at the destination is left untouched. Checkpoints, demonstrations, metrics and figures are all
written through it.
"""

import contextlib
import os
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path

_UMASK = os.umask(0)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, make_parents: bool = True) -> Iterator[Path]:
    """Yields a temporary path beside ``path``; on success it is fsynced and renamed to it.

    On an exception the temporary file is removed and ``path`` is left untouched.

    Args:
        path: The destination.
        make_parents: Create the destination's folder if it is missing (otherwise a missing
            folder is an ``OSError``).
    """
    target = Path(path)
    if make_parents:
        target.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent)
    os.close(handle)
    try:
        yield Path(temporary)
        with open(temporary, "rb+") as stream:
            os.fsync(stream.fileno())
        os.chmod(temporary, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the usual mode
        os.replace(temporary, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temporary)
        raise


class UnreadableFileError(ValueError):
    """A file the project wrote earlier cannot be read back (the message names it)."""


@contextlib.contextmanager
def reading(path: str | os.PathLike, what: str) -> Iterator[Path]:
    """Turns any failure to parse ``path`` inside the block into an ``UnreadableFileError``
    naming the file, what it should hold, and the remedy."""
    try:
        yield Path(path)
    except UnreadableFileError:
        raise
    except Exception as error:
        detail = f"{type(error).__name__}: {error}"[:300]
        raise UnreadableFileError(
            f"{path}: not a readable {what} ({detail}); delete it to recompute it"
        ) from error


_TEMPORARY = re.compile(r"^\..+\.[a-z0-9_]{8}$")
"""``atomic_path``'s temporary names: ``.<name>.`` and ``mkstemp``'s eight characters."""


def remove_stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Removes the temporary files a killed writer left under ``folder`` (a run that dies
    between ``mkstemp`` and the rename, e.g. by ``kill -9``, cannot clean up); returns them.
    Call it before a run resumes in ``folder``, never while another writes there."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    stale = [p for p in folder.rglob(".*") if p.is_file() and _TEMPORARY.match(p.name)]
    for path in stale:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
    return stale
