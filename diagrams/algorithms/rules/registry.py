"""The switching-rule interface and its registry.

A rule turns data a user has before deploying (held-out demonstrations, calibration rollouts,
the mixture's learned threshold and its certificate) into the settings of the switch on every
family's trials, and names the loop its switch runs in (``LOOPS``): what the switch compares
and whether it hands control back. Each rule is one module of ``diagrams.algorithms.rules``
that defines a class implementing ``SwitchingRule`` and registers an instance with
``register``; the registry finds every module of the package (``rules()`` imports them), so a
new rule is one new file. The
deployable study runs the registered rules as its arms, in their ``order``, and its tables and
figure read their ``label``.
"""

import dataclasses
import importlib
import pkgutil
from collections.abc import Collection, Mapping
from typing import Any, Protocol, runtime_checkable

LOOPS = {
    "policy": "the switch compares the policy's uncertainty and latches",
    "surprise": "the policy's uncertainty combined with the expert model's surprise, latched",
    "forecast": "the forecast's risk in its residual tube, with the study's hand-back",
    "point_forecast": "the forecast's risk without the tube, with the study's hand-back",
    "learned_risk": "the policy's novelty or a learned risk of failing (ThriftyDAgger), with "
    "the study's hand-back",
    "discrepancy": "a classifier of the learner straying from the expert, with the study's "
    "hand-back (LazyDAgger)",
    "discrepancy_immediate": "the same classifier, handing back as soon as it says the learner "
    "agrees (SafeDAgger)",
}
"""The loops a rule's switch can run in, by name (a job builds those it supports)."""

SWITCH_LOOP = "switch"
"""A rule's ``loop`` that means the study's own switch (``DeployableConfig.switch_loop``)."""


@dataclasses.dataclass(frozen=True)
class RuleInputs:
    """What the deployable study hands a rule to calibrate from.

    Attributes:
        config: The study's settings (``DeployableConfig``: its families, the peers' settings
            in ``config.rules``).
        context: The study's shared pools and data (``StudyContext``: the pools, the held-out
            signal, the paper's per-scenario thresholds, the CEM settings).
        learned_threshold: CEM's threshold over the mixture.
        certification: The certificate of that threshold (``certify``'s metrics).
    """

    config: Any
    context: Any
    learned_threshold: float
    certification: Mapping[str, Any]


@dataclasses.dataclass(frozen=True)
class Calibration:
    """A rule's settings for the switch.

    Attributes:
        threshold: The threshold on every family (``None``: one per family).
        armed_from_start: The switch is armed from t = 0 instead of from ``t'``.
        family_thresholds: Family label -> threshold, where ``threshold`` is ``None``.
        family_notes: Family label -> what the metrics say of the rule on that family.
        study_notes: What the metrics say of the rule's calibration (``rules.<name>``).
    """

    threshold: float | None
    armed_from_start: bool = False
    family_thresholds: Mapping[str, float] = dataclasses.field(default_factory=dict)
    family_notes: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)
    study_notes: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def for_family(self, label: str) -> float:
        """The threshold on the family ``label``."""
        if self.threshold is not None:
            return self.threshold
        if label not in self.family_thresholds:
            raise KeyError(f"the rule has no threshold for family {label!r}")
        return self.family_thresholds[label]


@runtime_checkable
class SwitchingRule(Protocol):
    """One way of setting the switch, compared as an arm of the deployable study.

    Attributes:
        name: The arm's key in the metrics (``families.<label>.arms.<name>``).
        label: Its name in tables and figures.
        order: Its place in tables (lower first).
        loop: Where its switch runs: a ``LOOPS`` name, or ``SWITCH_LOOP`` (the study's
            switch, whichever loop the config names).
        safety_arm: Runs on ``safety_trials``: the arms the safety verdict compares, and the
            learner alone, whose outcomes are every arm's hindsight oracle.
    """

    name: str
    label: str
    order: int
    loop: str
    safety_arm: bool

    def calibrate(self, inputs: RuleInputs) -> Calibration:
        """The switch's settings, from the study's data."""
        ...


_REGISTRY: dict[str, SwitchingRule] = {}
_DISCOVERED = False


def register(rule: SwitchingRule) -> SwitchingRule:
    """Adds ``rule`` under its name and returns it.

    Raises:
        TypeError: ``rule`` does not implement ``SwitchingRule``.
        ValueError: Another rule already has its name.
    """
    if not isinstance(rule, SwitchingRule):
        raise TypeError(f"{rule!r} does not implement SwitchingRule")
    if rule.loop != SWITCH_LOOP and rule.loop not in LOOPS:
        raise ValueError(
            f"rule {rule.name!r}: loop {rule.loop!r} is none of {[SWITCH_LOOP, *LOOPS]}"
        )
    if rule.name in _REGISTRY and _REGISTRY[rule.name] is not rule:
        raise ValueError(f"a switching rule named {rule.name!r} is registered already")
    _REGISTRY[rule.name] = rule
    return rule


def unregister(name: str) -> None:
    """Removes the rule ``name`` (a no-op when none has that name)."""
    _REGISTRY.pop(name, None)


def _discover() -> None:
    """Imports every module of ``diagrams.algorithms.rules`` (each registers its rule)."""
    global _DISCOVERED
    if _DISCOVERED:
        return
    package = importlib.import_module("diagrams.algorithms.rules")
    for module in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
        importlib.import_module(f"{package.__name__}.{module.name}")
    _DISCOVERED = True


def rules() -> tuple[SwitchingRule, ...]:
    """Every registered rule, in table order."""
    _discover()
    return tuple(sorted(_REGISTRY.values(), key=lambda rule: (rule.order, rule.name)))


def rule(name: str) -> SwitchingRule:
    """The registered rule ``name``; raises KeyError listing the names."""
    _discover()
    if name not in _REGISTRY:
        raise KeyError(f"no switching rule {name!r}; registered: {sorted(_REGISTRY)}")
    return _REGISTRY[name]


def arm_names(
    loop: str | None = None, safety_arm: bool | None = None, loops: Collection[str] | None = None
) -> tuple[str, ...]:
    """The registered rules' names in table order, optionally only those whose ``loop`` or
    ``safety_arm`` has the given value, or whose loop is among ``loops`` (the loops a job
    runs; ``SWITCH_LOOP`` always is)."""
    return tuple(
        r.name
        for r in rules()
        if (loop is None or r.loop == loop)
        and (safety_arm is None or r.safety_arm == safety_arm)
        and (loops is None or r.loop == SWITCH_LOOP or r.loop in loops)
    )
