"""Checkpoints: atomic writes, weights-only loading, one registry of model types."""

import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from systems.atomic import atomic_path

CHECKPOINT_FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint could not be written or read (the message names path and problem)."""


def _model_config_of(model: nn.Module) -> dict[str, Any]:
    method = getattr(model, "model_config", None)
    if not callable(method):
        raise CheckpointError(
            f"{type(model).__name__} is not checkpointable: it has no model_config() method"
        )
    config = method()
    if not isinstance(config, dict) or not isinstance(config.get("type"), str):
        raise CheckpointError(
            f"{type(model).__name__}.model_config() must return a dict with a 'type' string"
        )
    return config


_MODEL_BUILDERS: dict[str, Callable[[Mapping[str, Any]], nn.Module]] = {}
"""Model type name -> builder; the project's types register themselves in ``models``."""


def register_model_type(name: str, builder: Callable[[Mapping[str, Any]], nn.Module]) -> None:
    """Make another model type loadable by :func:`load_checkpoint`.

    The model must have ``model_config()`` returning a plain-type dict with
    ``"type": name``; ``builder(config)`` must rebuild it (weights are loaded
    afterwards).

    Args:
        name: The ``"type"`` value.
        builder: Function from the config dict to a freshly initialised model.
    """
    _MODEL_BUILDERS[name] = builder


def build_model_from_config(config: Mapping[str, Any]) -> nn.Module:
    """Rebuild a (randomly initialised) model from its ``model_config()`` dict.

    Args:
        config: Dictionary with a registered ``"type"``.

    Returns:
        The model.

    Raises:
        ValueError: If the type is unknown or the config is invalid.
    """
    if not isinstance(config, Mapping):
        raise ValueError(f"model config must be a dict, got {type(config).__name__}")
    import systems.learning.models  # noqa: F401  (registers the project's model types)

    model_type = config.get("type")
    builder = _MODEL_BUILDERS.get(model_type)  # type: ignore[arg-type]
    if builder is None:
        raise ValueError(f"unknown model type {model_type!r}; known: {sorted(_MODEL_BUILDERS)}")
    try:
        return builder(config)
    except (KeyError, TypeError) as exc:
        raise ValueError(f"invalid {model_type} config: {exc!r}") from exc


def _fsync_directory(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def save_checkpoint(
    path: str | os.PathLike[str],
    model: nn.Module,
    extra: dict[str, Any] | None = None,
) -> None:
    """Atomically write ``model`` (config + weights) and ``extra`` to ``path``.

    The payload ``{'format_version', 'model_config', 'state_dict', 'extra'}``
    is written through the project's atomic writer (``systems.atomic``): a
    temporary file in the same directory, re-read with
    ``torch.load(weights_only=True)`` (so an unloadable ``extra`` is caught
    now), fsynced and moved into place. On any failure the temporary file is
    removed and an existing file at ``path`` is left untouched. ``extra`` may
    hold only ``weights_only``-loadable values (``int``, ``float``, ``str``,
    ``bool``, ``None``, lists/tuples/dicts, tensors).

    Args:
        path: Destination file.
        model: Model with ``model_config()`` (e.g. :class:`BayesianMLP`,
            :class:`NormalizedPolicy`).
        extra: Additional metadata (default ``{}``).

    Raises:
        CheckpointError: If the model is not checkpointable or writing fails.
    """
    path = Path(path)
    if extra is not None and not isinstance(extra, dict):
        raise CheckpointError(f"extra for checkpoint {path} must be a dict or None")
    payload = {
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "model_config": _model_config_of(model),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "extra": {} if extra is None else extra,
    }
    directory = path.parent
    try:
        with atomic_path(path, make_parents=False) as temporary:
            with open(temporary, "wb") as stream:  # a stream: the archive's name is fixed
                torch.save(payload, stream)
            # Re-read now, so an extra that weights-only loading refuses is caught here.
            torch.load(temporary, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(
            f"cannot write checkpoint {path}: {type(exc).__name__}: {exc}"
        ) from exc
    _fsync_directory(directory)


def _short(exc: BaseException, limit: int = 300) -> str:
    text = f"{type(exc).__name__}: {exc}"
    return text if len(text) <= limit else text[:limit] + "..."


def load_checkpoint(
    path: str | os.PathLike[str], *, map_location: str | torch.device = "cpu"
) -> tuple[nn.Module, dict[str, Any]]:
    """Load a checkpoint written by :func:`save_checkpoint`.

    Uses ``torch.load(path, weights_only=True)``, rebuilds the model from the
    stored config and loads the weights strictly. The model is returned in
    eval mode with dropout sampling on (the layers' default).

    Args:
        path: Checkpoint file.
        map_location: Device for the loaded tensors.

    Returns:
        ``(model, extra)``.

    Raises:
        CheckpointError: If the file is missing, corrupt, of another format
            version, has an invalid config, or its ``state_dict`` does not match
            the config (missing/unexpected keys, shape mismatches).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist or is not a file")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:
        raise CheckpointError(
            f"checkpoint {path} is corrupt or unreadable ({_short(exc)})"
        ) from exc
    if not isinstance(payload, dict):
        raise CheckpointError(f"checkpoint {path} does not contain a checkpoint dict")
    missing = {"format_version", "model_config", "state_dict", "extra"} - set(payload)
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks entries {sorted(missing)}")
    version = payload["format_version"]
    if version != CHECKPOINT_FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format_version {version!r}, "
            f"expected {CHECKPOINT_FORMAT_VERSION}"
        )
    state_dict, extra = payload["state_dict"], payload["extra"]
    if not isinstance(state_dict, dict) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state_dict.items()
    ):
        raise CheckpointError(f"checkpoint {path}: state_dict must map names to tensors")
    if not isinstance(extra, dict):
        raise CheckpointError(f"checkpoint {path}: extra must be a dict")
    try:
        model = build_model_from_config(payload["model_config"])
    except ValueError as exc:
        raise CheckpointError(f"checkpoint {path} has an invalid model_config: {exc}") from exc

    expected = model.state_dict()
    problems = []
    missing_keys = sorted(set(expected) - set(state_dict))
    unexpected_keys = sorted(set(state_dict) - set(expected))
    if missing_keys:
        problems.append(f"missing keys {missing_keys}")
    if unexpected_keys:
        problems.append(f"unexpected keys {unexpected_keys}")
    mismatched = [
        f"{k}: stored {tuple(state_dict[k].shape)} vs config {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state_dict and tuple(state_dict[k].shape) != tuple(v.shape)
    ]
    if mismatched:
        problems.append("shape mismatch " + "; ".join(mismatched))
    if problems:
        raise CheckpointError(
            f"checkpoint {path}: state_dict does not match model_config: " + ", ".join(problems)
        )
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint {path}: cannot load state_dict ({_short(exc)})") from exc
    model.to(map_location)
    model.eval()
    return model, extra
