"""Config checks with one message convention: ``<Owner>.<field> must be ..., got <value>``."""

import math
from collections.abc import Sequence


def check_positive(owner: str, **values: float) -> None:
    """Raises ValueError for the first value that is not finite and > 0, naming its field."""
    for name, value in values.items():
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{owner}.{name} must be finite and > 0, got {value}")


def check_choice(owner: str, name: str, value: str, choices: Sequence[str]) -> None:
    """Raises ValueError unless ``value`` is one of ``choices``, naming the field."""
    if value not in choices:
        raise ValueError(f"{owner}.{name} must be one of {tuple(choices)}, got {value!r}")
