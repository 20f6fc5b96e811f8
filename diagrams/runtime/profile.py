"""Where a job spends its wall time, by stage, for ``timings.json``.

A job opens one ``StageProfile`` and makes it current (``with profile.active():``); any code
it calls marks its stages with ``stage("name")``, nested as ``"parent/child"``, without the
profile passed down (a ``stage`` outside an active profile records nothing). A stage entered
again (a DAgger round's refit each round, an ensemble's members) adds up: its entry holds the
total seconds and the number of times it ran.

    profile = StageProfile()
    with profile.active():
        with stage("training"):
            with stage("member"):
                ...
    timings["stages"] = profile.summary()
    # {"training": {"seconds": 12.3, "calls": 1}, "training/member": {...}}

Wall-clock figures belong in ``timings.json`` only: ``metrics.json`` must not change between
two runs.
"""

import contextlib
import contextvars
import time
from collections.abc import Iterator

_CURRENT: contextvars.ContextVar["StageProfile | None"] = contextvars.ContextVar(
    "stage_profile", default=None
)


class StageProfile:
    """Seconds and calls per stage path, in the order the stages first ran."""

    def __init__(self) -> None:
        self._seconds: dict[str, float] = {}
        self._calls: dict[str, int] = {}
        self._path: list[str] = []

    @contextlib.contextmanager
    def active(self) -> Iterator["StageProfile"]:
        """Makes this the profile that ``stage`` records into, for the block."""
        token = _CURRENT.set(self)
        try:
            yield self
        finally:
            _CURRENT.reset(token)

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Times the block as ``name`` under the stages open around it."""
        if not name or "/" in name:
            raise ValueError(f"a stage's name must be non-empty and free of '/', got {name!r}")
        self._path.append(name)
        path = "/".join(self._path)
        self._seconds.setdefault(path, 0.0)
        self._calls[path] = self._calls.get(path, 0) + 1
        began = time.perf_counter()
        try:
            yield
        finally:
            self._seconds[path] += time.perf_counter() - began
            self._path.pop()

    def summary(self) -> dict[str, dict]:
        """``{path: {"seconds", "calls", "share"}}``; ``share`` is of the top-level stages'
        total (so a top-level stage's share says where the job's time went)."""
        top = sum(s for path, s in self._seconds.items() if "/" not in path) or 1.0
        return {
            path: {
                "seconds": seconds,
                "calls": self._calls[path],
                "share": seconds / top,
            }
            for path, seconds in self._seconds.items()
        }


@contextlib.contextmanager
def stage(name: str) -> Iterator[None]:
    """Times the block in the current profile (``StageProfile.active``); does nothing when no
    profile is active."""
    profile = _CURRENT.get()
    if profile is None:
        yield
        return
    with profile.stage(name):
        yield
