"""Writing an experiment's output folder: atomic files, metrics.json, report.md, figures.

Every file is written to a temporary file in the destination folder and renamed into place, so
an interrupted run never leaves a half-written file behind.
"""

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from systems.atomic import atomic_path

__all__ = [
    "atomic_path",
    "save_figure",
    "to_jsonable",
    "without_keys",
    "write_job_outputs",
    "write_json",
    "write_text",
]


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Atomically writes ``text`` (UTF-8) to ``path``."""
    with atomic_path(path) as temporary:
        temporary.write_text(text, encoding="utf-8")
    return Path(path)


def to_jsonable(value: Any) -> Any:
    """Converts numpy scalars/arrays and non-finite floats (to None) for strict JSON."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def without_keys(value: Any, names: tuple[str, ...]) -> Any:
    """``value`` with every dict entry named in ``names`` removed, at any depth (e.g. the
    wall-clock ``train_seconds`` that must stay out of ``metrics.json``)."""
    if isinstance(value, dict):
        return {k: without_keys(v, names) for k, v in value.items() if k not in names}
    if isinstance(value, list | tuple):
        return [without_keys(v, names) for v in value]
    return value


def write_json(path: str | os.PathLike, data: Any) -> Path:
    """Atomically writes ``data`` as indented, key-sorted, strict JSON."""
    text = json.dumps(to_jsonable(data), indent=2, sort_keys=True, allow_nan=False)
    return write_text(path, text + "\n")


def save_figure(figure, path: str | os.PathLike, dpi: int = 120) -> Path:
    """Atomically saves a matplotlib figure as PNG and closes it."""
    import matplotlib.pyplot as plt

    with atomic_path(path) as temporary:
        figure.savefig(temporary, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(figure)
    return Path(path)


def write_job_outputs(
    output: Path, metrics: dict, timings: dict, config_yaml: str, report: str
) -> dict:
    """A job's final files: ``metrics.json``, ``timings.json``, ``config.yaml``, ``report.md``
    (each atomically); returns the metrics with the timings beside them."""
    write_json(output / "metrics.json", metrics)
    write_json(output / "timings.json", timings)
    write_text(output / "config.yaml", config_yaml)
    write_text(output / "report.md", report)
    return metrics | {"timings": timings}
