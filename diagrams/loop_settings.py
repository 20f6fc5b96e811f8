"""The control loop's shared settings: declared once per job, copied into every box.

The expert, the policy, the switch and the camera stack each run at the control period, and
the expert, the policy and the switch each bound the force at the actuator's limit. Each box's
config carries its own copy, so a box also works on its own; a job declares each setting once
(its ``control_period`` and its plant's ``force_limit``) and :func:`share_loop_settings` writes
it into the boxes. :func:`check_loop_settings` is the builders' guard for boxes composed by
hand.
"""

import dataclasses
from collections.abc import Mapping, Sequence


def _resolve(root: object, path: str) -> object:
    value = root
    for name in path.split("."):
        value = value[name] if isinstance(value, Mapping) else getattr(value, name)
    return value


def _class_default(owner: object, name: str) -> object:
    for field in dataclasses.fields(owner):
        if field.name == name:
            if field.default is not dataclasses.MISSING:
                return field.default
            if field.default_factory is not dataclasses.MISSING:
                return field.default_factory()
    raise ValueError(f"{type(owner).__name__} has no field {name!r} with a default")


def share_loop_settings(config: object, name: str, shared: Mapping[str, Sequence[str]]) -> None:
    """Writes each declared setting into the boxes that carry a copy of it.

    Args:
        config: A job's config tree (dataclasses; mappings are indexed by key).
        name: The tree's name, for messages (e.g. ``"ImitationConfig"``).
        shared: Declaring field path -> the box fields that take its value, e.g.
            ``{"control_period": ["mpc.period", "policy.period"]}``.

    Raises:
        ValueError: A box's copy was set to another value than the declared one (its class
            default counts as unset): the message names both fields and tells which to set.
    """
    for source, targets in shared.items():
        value = _resolve(config, source)
        for target in targets:
            owner_path, _, field = target.rpartition(".")
            owner = _resolve(config, owner_path) if owner_path else config
            current = getattr(owner, field)
            if current != value and current != _class_default(owner, field):
                raise ValueError(
                    f"{name}.{target} is {current}, but the loop declares it once, as "
                    f"{name}.{source} = {value}: set {source} and leave {target} out"
                )
            setattr(owner, field, value)


def check_loop_settings(**settings: Mapping[str, float]) -> None:
    """Raises ValueError unless the loop's boxes agree on their shared settings.

    Each keyword names a setting, its value a ``{field path: value}`` map of the places that
    declare it, e.g. ``period={"mpc.period": 0.02, "policy.period": 0.02}``; the error names
    every place and its value.
    """
    for name, places in settings.items():
        values = {float(v) for v in places.values()}
        if len(values) > 1:
            listed = ", ".join(f"{place} = {value}" for place, value in places.items())
            raise ValueError(f"the loop's {name} must be one value, got {listed}")
