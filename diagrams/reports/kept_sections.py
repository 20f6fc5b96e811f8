"""Sections of a results file kept for the jobs a results folder has not run.

``safe-mpc-results --keep-missing`` renders every job it has metrics of and keeps, verbatim
and marked as kept, the previous file's section of every other job (each section names the
sha256 of the ``metrics.json`` it was rendered from), so that rerunning one job does not
erase the others' tables.
"""

KEPT_NOTE = "Kept from the previous results file: this results folder has no such metrics."


def previous_sections(text: str) -> dict[str, list[str]]:
    """A results file's sections by heading (``## title``), each without its heading; only
    those rendered from a ``metrics.json`` (a ``From ...`` line), not the ``not run`` ones."""
    sections, title = {}, None
    for line in text.splitlines():
        if line.startswith("## "):
            title = line[3:]
            sections[title] = []
        elif title is not None:
            sections[title].append(line)
    kept = {}
    for title, body in sections.items():
        lines = [line for line in body if line != KEPT_NOTE]
        while lines and not lines[0]:
            lines.pop(0)
        if lines and lines[0].startswith("From "):
            kept[title] = lines
    return kept


__all__ = ["KEPT_NOTE", "previous_sections"]
