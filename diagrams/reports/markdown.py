"""Markdown cells and tables for the reports and ``docs/results.md``."""

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

MISSING = "-"
"""What a table shows for a figure the metrics do not have."""


def fmt(value: Any, spec: str = ".3g") -> str:
    """One table cell: a number in ``spec``, a string as it is, ``MISSING`` for ``None``.

    Args:
        value: The figure.
        spec: A format specification for numbers (e.g. ``".2f"``).
    """
    if value is None:
        return MISSING
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float) and spec.endswith("d"):  # a count stored as a float
        return format(int(value), spec) if value.is_integer() else format(value, "g")
    if isinstance(value, int | float):
        return format(value, spec)
    return str(value)


def table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    """A markdown table's lines.

    Args:
        header: Column titles.
        rows: Cells, one sequence per row, as many as ``header``.
    """
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


def get(mapping: Any, *keys: str | int) -> Any:
    """``mapping[k0][k1]...``, or ``None`` where a level is missing.

    Args:
        mapping: Nested dicts (and lists, indexed by int keys).
        *keys: The path of keys.
    """
    value = mapping
    for key in keys:
        if isinstance(value, Mapping) and key in value:
            value = value[key]
        elif isinstance(value, list) and isinstance(key, int) and -len(value) <= key < len(value):
            value = value[key]
        else:
            return None
    return value


def stage_lines(stages: dict[str, dict]) -> list[str]:
    """A markdown table of a profile's summary, indented by depth, for a job's report."""
    rows = [
        [
            "&nbsp;&nbsp;" * path.count("/") + path.rsplit("/", 1)[-1],
            f"{entry['seconds']:.1f}",
            str(entry["calls"]),
            f"{entry['share']:.1%}" if "/" not in path else "",
        ]
        for path, entry in stages.items()
    ]
    return table(["stage", "seconds", "runs", "share of the job"], rows)
