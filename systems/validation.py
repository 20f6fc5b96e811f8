"""Config checks with one message convention: ``<Owner>.<field> must be ..., got <value>``.

Every config's ``validate()`` (run by its job, and by ``__post_init__`` for the model
architectures that code constructs) raises ``ValueError`` through these, so a bad value in any
YAML names the class and the field, and the range it must lie in.
"""

import dataclasses
import math
import numbers
from collections.abc import Sequence


def _is_real(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def check_positive(owner: str, **values: float) -> None:
    """Raises ValueError for the first value that is not finite and > 0, naming its field."""
    for name, value in values.items():
        if not (_is_real(value) and math.isfinite(value) and value > 0):
            raise ValueError(f"{owner}.{name} must be finite and > 0, got {value!r}")


def check_non_negative(owner: str, **values: float) -> None:
    """Raises ValueError for the first value that is not finite and >= 0, naming its field."""
    for name, value in values.items():
        if not (_is_real(value) and math.isfinite(value) and value >= 0):
            raise ValueError(f"{owner}.{name} must be finite and >= 0, got {value!r}")


def check_probability(owner: str, **values: float) -> None:
    """Raises ValueError for the first value outside the open interval (0, 1)."""
    for name, value in values.items():
        if not (_is_real(value) and 0 < value < 1):
            raise ValueError(f"{owner}.{name} must lie in (0, 1), got {value!r}")


def check_between(owner: str, low: float, high: float, **values: float) -> None:
    """Raises ValueError for the first value outside the closed interval ``[low, high]``."""
    for name, value in values.items():
        if not (_is_real(value) and low <= value <= high):
            raise ValueError(f"{owner}.{name} must lie in [{low:g}, {high:g}], got {value!r}")


def check_count(owner: str, minimum: int = 1, **values: int) -> None:
    """Raises ValueError for the first value that is not an integer >= ``minimum``."""
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
            raise ValueError(f"{owner}.{name} must be an integer >= {minimum}, got {value!r}")


def check_choice(owner: str, name: str, value: str, choices: Sequence[str]) -> None:
    """Raises ValueError unless ``value`` is one of ``choices``, naming the field."""
    if value not in choices:
        raise ValueError(f"{owner}.{name} must be one of {tuple(choices)}, got {value!r}")


def check_window(
    owner: str, name: str, window: Sequence[float], low: float = 0.0, high: float = math.inf
) -> None:
    """Raises ValueError unless ``window`` is ``[a, b]`` with ``low <= a <= b <= high``."""
    if (
        len(window) != 2
        or not all(_is_real(bound) and math.isfinite(bound) for bound in window)
        or not low <= window[0] <= window[1] <= high
    ):
        raise ValueError(
            f"{owner}.{name} must be [a, b] with {low:g} <= a <= b <= {high:g}, got {window!r}"
        )


def check_simulator_config(owner: str, config) -> None:
    """Raises ValueError for a Drake ``SimulatorConfig`` the Simulator cannot run, naming the
    field (``<owner>.max_step_size`` etc.)."""
    check_positive(owner, max_step_size=config.max_step_size, accuracy=config.accuracy)
    check_non_negative(owner, target_realtime_rate=config.target_realtime_rate)
    if not (_is_real(config.start_time) and math.isfinite(config.start_time)):
        raise ValueError(f"{owner}.start_time must be finite, got {config.start_time!r}")


def _children(config) -> list[tuple[str, object]]:
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return [(f.name, getattr(config, f.name)) for f in dataclasses.fields(config)]
    if isinstance(config, dict):
        return [(f"[{key!r}]", value) for key, value in config.items()]
    return []


def check_config_tree(config, owner: str) -> None:
    """The conventions every job config follows, checked at any depth of its tree: a field
    named ``seed`` or ``*_seed`` is an integer >= 0 (numpy refuses negative seeds), ``workers``
    and ``*_threads`` integers >= 1, and every Drake ``SimulatorConfig`` runnable. Errors name
    the field's path from ``owner``."""
    from pydrake.systems.analysis import SimulatorConfig

    for name, value in _children(config):
        path = f"{owner}.{name}" if not name.startswith("[") else f"{owner}{name}"
        if isinstance(value, SimulatorConfig):
            check_simulator_config(path, value)
        elif name == "seed" or name.endswith("_seed"):
            check_count(owner, minimum=0, **{name: value})
        elif name == "workers" or name.endswith("_threads"):
            check_count(owner, **{name: value})
        else:
            check_config_tree(value, path)
