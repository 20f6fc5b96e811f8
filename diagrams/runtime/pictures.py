"""Pictures of a job's diagram: Drake's Graphviz text, rendered to SVG where ``dot`` exists."""

import shutil
import subprocess
from pathlib import Path

from pydrake.systems.framework import Diagram

from diagrams.runtime.outputs import write_text


def write_diagram_picture(diagram: Diagram, path: str | Path, max_depth: int = 1) -> list[Path]:
    """Writes ``diagram.GetGraphvizString(max_depth)`` to ``path`` and, if Graphviz's ``dot``
    is on the ``PATH``, its SVG beside it (``path`` with the suffix ``.svg``).

    Returns:
        The files written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text(path, diagram.GetGraphvizString(max_depth=max_depth))
    written = [path]
    dot = shutil.which("dot")
    if dot is not None:
        svg = path.with_suffix(".svg")
        rendered = subprocess.run(
            [dot, "-Tsvg", str(path)], capture_output=True, text=True, check=True
        ).stdout
        write_text(svg, rendered)
        written.append(svg)
    return written


__all__ = ["write_diagram_picture"]
