"""What happens at ``t'``: the ``Disturbance`` protocol, its kinds, and families to draw from.

A ``Disturbance`` is configured before a rollout and, if it ``interrupts``, applied at ``t'``:

* ``PlantParameterChange``: named plant parameters take new values (the paper's cart-mass
  change; any parameter of ``task.parameter_names``), and the expert's model too if it is told;
* ``NovelObjectAppears``: an object appears in the camera's view (the vision experiment);
* ``NoDisturbance``: nothing changes (``t'`` still arms the switch and starts the reward).

A family (``ParameterChangeFamily``, ``NovelObjectFamily``) is the picklable description a
``RolloutSpec`` carries; the worker draws the rollout's disturbance from it with the rollout's
own generator, after the start, ``t'`` and the mask seed.
"""

import dataclasses
import math
from collections.abc import Mapping
from typing import Protocol, runtime_checkable

import numpy as np

from systems.perception.novel_object import NovelObjectConfig, NovelObjectSpec


@runtime_checkable
class Disturbance(Protocol):
    """What happens at ``time`` (s; ``inf``: nothing happens).

    Attributes:
        time: ``t'``.
        interrupts: Whether the simulation stops at ``t'`` to ``apply`` it (a parameter change)
            or the diagram changes by itself at ``t'`` once configured (a novel object).
    """

    time: float
    interrupts: bool

    def configure(self, loop, root_context) -> None:
        """Prepares the rollout's context before the simulator is initialised."""
        ...

    def apply(self, loop, root_context) -> None:
        """Changes the context at ``t'`` (only called when ``interrupts``)."""
        ...


@dataclasses.dataclass
class NoDisturbance:
    """Nothing happens (``time`` is ``inf``)."""

    time: float = math.inf
    interrupts: bool = False

    def configure(self, loop, root_context) -> None:
        """Nothing to prepare."""

    def apply(self, loop, root_context) -> None:
        """Nothing to change."""


@dataclasses.dataclass
class PlantParameterChange:
    """Named plant parameters take new values at ``time`` (the paper's cart-mass change).

    Attributes:
        time: ``t'``.
        values: Parameter name -> value from ``t'`` on (names of ``task.parameter_names``).
        expert_knows: The expert's model gets the same values at ``t'`` (an adaptive expert);
            otherwise it keeps planning with the nominal ones.
    """

    time: float
    values: Mapping[str, float]
    expert_knows: bool = False
    interrupts: bool = True

    def configure(self, loop, root_context) -> None:
        """Checks the names against the task (nothing changes before ``t'``)."""
        unknown = set(self.values) - set(loop.task.parameter_names)
        if unknown:
            raise ValueError(
                f"PlantParameterChange.values names {sorted(unknown)}, not parameters of the "
                f"{loop.task.name} task {loop.task.parameter_names}"
            )

    def apply(self, loop, root_context) -> None:
        """Sets the plant's parameters (and the expert's model's, if it knows)."""
        plant_context = loop.plant.GetMyMutableContextFromRoot(root_context)
        loop.task.set_plant_parameters(loop.plant, plant_context, self.values)
        if self.expert_knows:
            expert_context = loop.expert.GetMyMutableContextFromRoot(root_context)
            loop.expert.set_model_parameters(expert_context, **self.values)


@runtime_checkable
class RendersNovelObject(Protocol):
    """An observation box that can show a novel object (e.g. ``CartPoleCameraObservation``)."""

    def configure_novel_object(
        self, root_context, spec: NovelObjectSpec | None, appear_time: float
    ) -> None:
        """Sets the rollout's object (``None``: none) and when it appears."""
        ...


@dataclasses.dataclass
class NovelObjectAppears:
    """An object (``spec``; ``None``: none) appears in the camera's view at ``time``."""

    time: float
    spec: NovelObjectSpec | None
    interrupts: bool = False

    def configure(self, loop, root_context) -> None:
        """Places the object (it becomes visible at ``t'`` by itself)."""
        if not isinstance(loop.observation, RendersNovelObject):
            raise ValueError(
                "NovelObjectAppears needs an observation box that renders one "
                f"(CartPoleCameraObservation), got {type(loop.observation).__name__}"
            )
        loop.observation.configure_novel_object(root_context, self.spec, self.time)

    def apply(self, loop, root_context) -> None:
        """Nothing: the object's pose output switches at ``t'``."""


@runtime_checkable
class DisturbanceFamily(Protocol):
    """Where a rollout's disturbance is drawn from (picklable, part of a ``RolloutSpec``)."""

    def draw(self, time: float, rng: np.random.Generator) -> Disturbance:
        """The rollout's disturbance at ``time``, drawn with the rollout's generator."""
        ...


@dataclasses.dataclass(frozen=True)
class ParameterChangeFamily:
    """Always the same parameter change (nothing is drawn but ``t'``).

    Attributes:
        values: ``(name, value)`` pairs set at ``t'``.
        expert_knows: The expert's model gets them too.
    """

    values: tuple[tuple[str, float], ...]
    expert_knows: bool = False

    def draw(self, time: float, rng: np.random.Generator) -> PlantParameterChange:
        """``PlantParameterChange`` at ``time``."""
        return PlantParameterChange(time, dict(self.values), self.expert_knows)


def parameter_change(
    name: str, value: float | None, expert_knows: bool
) -> ParameterChangeFamily | None:
    """The family that sets the plant parameter ``name`` to ``value`` at ``t'`` (``None``
    when ``value`` is ``None``: nothing changes); e.g. the paper's ``("cart_mass", 0.1)``."""
    if value is None:
        return None
    return ParameterChangeFamily(((name, float(value)),), expert_knows)


@dataclasses.dataclass(frozen=True)
class NovelObjectFamily:
    """An object drawn from ``objects`` appears at ``t'``."""

    objects: NovelObjectConfig

    def draw(self, time: float, rng: np.random.Generator) -> NovelObjectAppears:
        """``NovelObjectAppears`` with an object drawn from ``objects``."""
        return NovelObjectAppears(time, NovelObjectSpec.draw(self.objects, rng))


@dataclasses.dataclass(frozen=True)
class DisturbanceMixture:
    """One of several families, drawn by weight for each rollout: the disturbances a deployed
    switch may meet (e.g. the paper's three cart masses, other parameters, other magnitudes).

    Attributes:
        members: ``(weight, family)`` pairs; weights are positive and need not sum to one
            (``None`` as a family: nothing changes at ``t'``).
    """

    members: tuple[tuple[float, DisturbanceFamily | None], ...]

    def __post_init__(self) -> None:
        if not self.members:
            raise ValueError("DisturbanceMixture.members must name at least one family")
        for index, (weight, _) in enumerate(self.members):
            if not (math.isfinite(weight) and weight > 0):
                raise ValueError(
                    f"DisturbanceMixture.members[{index}] weight must be finite and > 0, "
                    f"got {weight}"
                )

    def probabilities(self) -> np.ndarray:
        """Each member's probability (the weights normalised)."""
        weights = np.array([weight for weight, _ in self.members], dtype=float)
        return weights / weights.sum()

    def draw(self, time: float, rng: np.random.Generator) -> Disturbance:
        """A member by weight, then that member's disturbance at ``time`` (same generator)."""
        index = int(rng.choice(len(self.members), p=self.probabilities()))
        family = self.members[index][1]
        return NoDisturbance(time) if family is None else family.draw(time, rng)
