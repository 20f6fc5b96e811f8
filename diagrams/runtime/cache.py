"""One artifact cache for every stage: a file is reused only when its key matches.

A key is the sha256 of the typed settings the artifact depends on (``settings_key``): each part
is rendered canonically (``yaml_dump_typed`` for configs, sorted JSON for plain values) under its
name, so a change to any setting that matters gives another key, and settings that do not
matter are simply not passed. Every key also covers the project's source (``source_digest``):
code that changed may change the result. The key is stored inside the artifact (a checkpoint's
extra, an ``.npz`` entry), so a stale file is recomputed and overwritten, never silently reused.
"""

import dataclasses
import functools
import hashlib
import io
import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from pydrake.common.yaml import yaml_dump_typed

from diagrams.runtime.outputs import atomic_path, to_jsonable
from systems.atomic import reading

KEY_ENTRY = "cache_key"
"""Where an artifact stores its key (checkpoint extra / ``.npz`` entry)."""


def canonical(value: Any) -> str:
    """``value`` as canonical text: a typed config as ``yaml_dump_typed`` writes it, a mapping
    entry by entry (sorted by name, each entry canonical), anything else as sorted JSON."""
    if dataclasses.is_dataclass(value) or hasattr(type(value), "__fields__"):
        return yaml_dump_typed(value)
    if isinstance(value, Mapping):
        return "".join(f"{name}\n{canonical(value[name])}\n" for name in sorted(value))
    return json.dumps(to_jsonable(value), sort_keys=True)


_PACKAGES = ("systems", "diagrams")
"""The project's packages: their source is part of every key."""


@functools.lru_cache(maxsize=1)
def source_digest() -> str:
    """The sha256 (hex) of the project's Python source (every ``.py`` of ``systems`` and
    ``diagrams``, by relative path): an artifact made by other code is never reused."""
    root = Path(__file__).resolve().parents[2]
    digest = hashlib.sha256()
    for package in _PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            digest.update(f"{path.relative_to(root).as_posix()}\n".encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def settings_key(**parts: Any) -> str:
    """The sha256 (hex) of the named parts, each rendered canonically, and of the source.

    Args:
        **parts: Typed configs (dataclasses or Drake's configs) or plain values (numbers,
            strings, lists, dicts, other keys).
    """
    digest = hashlib.sha256()
    digest.update(f"source\n{source_digest()}\n".encode())
    for name in sorted(parts):
        digest.update(f"{name}\n{canonical(parts[name])}\n".encode())
    return digest.hexdigest()


class ArtifactCache:
    """Get-or-compute for checkpoints and array files.

    Args:
        reuse: Reuse an artifact whose key matches (``False``: always recompute).
    """

    def __init__(self, reuse: bool = True) -> None:
        self.reuse = reuse

    def checkpoint(self, path: Path, key: str, compute: Callable[[], tuple]) -> tuple:
        """``(model, extra)`` from ``path`` if its key matches, else ``compute()``'s, saved.

        ``extra`` must be plain types (it is stored beside the weights).
        """
        from systems.learning import load_checkpoint, save_checkpoint  # torch only when used

        path = Path(path)
        if self.reuse and path.exists():
            model, extra = load_checkpoint(path)
            if extra.get(KEY_ENTRY) == key:
                return model, extra
        model, extra = compute()
        extra = dict(extra) | {KEY_ENTRY: key}
        save_checkpoint(path, model, extra)
        return model, extra

    def arrays(
        self, path: Path, key: str, compute: Callable[[], dict[str, np.ndarray]]
    ) -> dict[str, np.ndarray]:
        """The arrays of ``path`` if its key matches, else ``compute()``'s, saved atomically."""
        path = Path(path)
        if self.reuse and path.exists():
            with reading(path, "arrays file (.npz)"), np.load(path, allow_pickle=False) as data:
                if KEY_ENTRY in data.files and str(data[KEY_ENTRY]) == key:
                    return {name: data[name] for name in data.files if name != KEY_ENTRY}
        arrays = compute()
        buffer = io.BytesIO()
        np.savez_compressed(buffer, **{KEY_ENTRY: np.array(key)}, **arrays)
        with atomic_path(path) as temporary:
            temporary.write_bytes(buffer.getvalue())
        return arrays
