"""The deployable switch's settings: the disturbance families, the peers' rules and the study's
sizes (the arms it compares are the registered rules, ``diagrams.algorithms.rules``)."""

import dataclasses
import math
from collections.abc import Sequence

from diagrams.algorithms.certification import CertificationConfig
from diagrams.algorithms.objectives import ObjectiveConfig
from diagrams.algorithms.rules.registry import LOOPS
from diagrams.disturbances import (
    DisturbanceFamily,
    DisturbanceMixture,
    NovelObjectFamily,
    ParameterChangeFamily,
)
from diagrams.expert_models import ExpertModel, IdentifiedModel
from systems.model_surprise import ModelSurpriseConfig
from systems.perception.novel_object import NovelObjectConfig
from systems.recoverability import ForecastConfig
from systems.switch import HandBackConfig
from systems.validation import check_count, check_non_negative, check_probability, check_window


@dataclasses.dataclass
class FamilyConfig:
    """One disturbance family: plant parameters that take new values at ``t'``, or a novel
    object that appears then.

    Attributes:
        label: Its name in tables (e.g. ``cart_mass=0.1``).
        values: Parameter name -> value from ``t'`` on (empty: nothing changes).
        weight: Its weight in the mixture the threshold is learned on (0: held out, evaluated
            only).
        disturbance_time_range: ``t'`` window of its evaluation (``None``: the study's).
        novel_object: An object drawn from the job's ``novel_objects`` appears at ``t'`` instead
            (the camera job; ``values`` must then be empty).
    """

    label: str = ""
    values: dict[str, float] = dataclasses.field(default_factory=dict)
    weight: float = 0.0
    disturbance_time_range: list[float] | None = None
    novel_object: bool = False

    def validate(self, owner: str, parameter_names: Sequence[str]) -> None:
        """Raises ValueError naming the bad field (``owner`` is the path it sits at)."""
        unknown = set(self.values) - set(parameter_names)
        if unknown:
            raise ValueError(
                f"{owner}.values names {sorted(unknown)}, not parameters {list(parameter_names)}"
            )
        if self.novel_object and self.values:
            raise ValueError(
                f"{owner}: a family is a novel object or parameter values, got both "
                f"(values {self.values})"
            )
        check_non_negative(owner, weight=self.weight)
        if self.disturbance_time_range is not None:
            check_window(owner, "disturbance_time_range", self.disturbance_time_range)

    def family(
        self, expert_knows: bool, novel_objects: NovelObjectConfig | None = None
    ) -> DisturbanceFamily | None:
        """The picklable family a ``RolloutSpec`` carries (``None`` when nothing changes);
        ``novel_objects`` is where a novel-object family draws its objects from."""
        if self.novel_object:
            if novel_objects is None:
                raise ValueError(f"family {self.label!r} is a novel object, but none is given")
            return NovelObjectFamily(novel_objects)
        if not self.values:
            return None
        return ParameterChangeFamily(tuple(sorted(self.values.items())), expert_knows)

    def description(self) -> dict:
        """What the metrics say of the family."""
        return {"values": dict(self.values)} | ({"novel_object": True} if self.novel_object else {})


def _default_families() -> list[FamilyConfig]:
    paper = [
        FamilyConfig(f"cart_mass={mass:g}", {"cart_mass": mass}, weight=1.0)
        for mass in (0.1, 0.2, 0.3)
    ]
    held_out = [
        FamilyConfig("cart_mass=0.05", {"cart_mass": 0.05}),  # another magnitude
        FamilyConfig("pole_mass=0.3", {"pole_mass": 0.3}),  # another parameter: 3x the pole
        FamilyConfig("gravity=12.25", {"gravity": 12.25}),  # another parameter: +25%
        FamilyConfig(  # another time: the paper's hardest mass while balancing
            "cart_mass=0.1 late", {"cart_mass": 0.1}, disturbance_time_range=[1.5, 3.0]
        ),
    ]
    return paper + held_out


@dataclasses.dataclass
class SwitchingRulesConfig:
    """The peers' rules.

    Attributes:
        fixed_threshold: DropoutDAgger's hand-picked threshold.
        thrifty_target_rate: ThriftyDAgger's target rate of help requests on held-out states.
        conformal_alpha: Split conformal's allowed rate of hand-overs on nominal episodes.
        conformal_episodes: Nominal learner-only episodes that calibrate it.
        risk_episodes: Learner-only episodes of the mixture that ThriftyDAgger's risk and
            SafeDAgger's classifier are fitted on.
        risk_discount: ThriftyDAgger's discount per tick of its risk's targets.
        discrepancy_quantile: SafeDAgger's "strays" level: this quantile of the learner's
            distance from the expert on held-out demonstrations.
    """

    fixed_threshold: float = 3.0  # the middle of the paper-study grid
    thrifty_target_rate: float = 0.01  # ThriftyDAgger's default-scale target
    conformal_alpha: float = 0.1
    conformal_episodes: int = 50  # ceil(51 * 0.9) = 46th of 50 scores
    risk_episodes: int = 40  # about 8000 visited states
    risk_discount: float = 0.99  # a failure 1.4 s ahead counts half
    discrepancy_quantile: float = 0.9

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        owner = "SwitchingRulesConfig"
        check_non_negative(owner, fixed_threshold=self.fixed_threshold)
        check_probability(
            owner,
            thrifty_target_rate=self.thrifty_target_rate,
            conformal_alpha=self.conformal_alpha,
        )
        check_count(owner, conformal_episodes=self.conformal_episodes)
        check_count(owner, risk_episodes=self.risk_episodes)
        check_probability(
            owner,
            risk_discount=self.risk_discount,
            discrepancy_quantile=self.discrepancy_quantile,
        )


@dataclasses.dataclass
class DeployableConfig:
    """The deployable switch's study.

    Attributes:
        enabled: Run it (after the paper's per-scenario study).
        families: The disturbance families; those with a positive weight form the mixture.
        objective: What CEM maximises (``constrained`` keeps failures within its tolerance).
        environments_per_episode: CEM's shared environments per episode (more than the
            per-scenario study's: they are drawn from the mixture).
        certification: The calibration of the learned threshold.
        rules: The peers' rules.
        signal: The switching signal: the policy's uncertainty combined with the expert
            model's one-step surprise (``systems.model_surprise``), or ``null`` for the policy's
            uncertainty alone (the paper's).
        detection_trials: Learner-only trials per family that measure how well each signal
            detects it (AUROC of its peak after ``t'`` against its peak before).
        trials: Fresh trials per family and arm.
        safety_trials: Fresh trials per family of the two arms the safety verdict compares
            (the rules that are a ``safety_arm``: the expert alone and the deployable switch);
            ``None``: ``trials``.
            The other arms run the first ``trials`` of them (the same seeds).
        seed: Seed of those trials.
        expert_model: What the study's expert knows of a change (``diagrams.expert_models``):
            identified online by default, since a deployed switch cannot count on being told;
            ``!ToldModel {}`` is the paper's setting.
        switch_loop: The loop of the study's own switch (CEM over the mixture, its
            certificate and the ``mixture_cem`` and ``deployable`` arms; a
            ``diagrams.algorithms.rules.LOOPS`` name): the forecast's risk in its residual
            tube by default.
        forecast: The forecast of the ``forecast`` and ``point_forecast`` loops (empty
            limits: the task's ``forecast_limits``).
        hand_back: When the loops that hand control back do so.
    """

    enabled: bool = True
    families: list[FamilyConfig] = dataclasses.field(default_factory=_default_families)
    objective: ObjectiveConfig = dataclasses.field(
        default_factory=lambda: ObjectiveConfig(name="constrained")
    )
    environments_per_episode: int = 8  # about two per family of the mixture
    certification: CertificationConfig = dataclasses.field(default_factory=CertificationConfig)
    rules: SwitchingRulesConfig = dataclasses.field(default_factory=SwitchingRulesConfig)
    signal: ModelSurpriseConfig | None = dataclasses.field(default_factory=ModelSurpriseConfig)
    detection_trials: int = 50
    trials: int = 100
    safety_trials: int | None = None
    seed: int = 8675309
    expert_model: ExpertModel = dataclasses.field(default_factory=IdentifiedModel)
    switch_loop: str = "forecast"
    forecast: ForecastConfig = dataclasses.field(default_factory=ForecastConfig)
    hand_back: HandBackConfig = dataclasses.field(default_factory=HandBackConfig)

    def largest_threshold(self) -> float:
        """The largest threshold the study's switch may learn (``inf``: no bound)."""
        if self.switch_loop in ("forecast", "point_forecast"):
            return self.forecast.largest_threshold
        return math.inf

    def switch_description(self) -> dict:
        """What determines the study's switch (part of CEM's cache key)."""
        description = {"loop": self.switch_loop}
        if self.switch_loop in ("forecast", "point_forecast"):
            description["forecast"] = dataclasses.asdict(self.forecast)
        if self.switch_loop in ("forecast", "point_forecast"):
            description["hand_back"] = dataclasses.asdict(self.hand_back)
        if self.switch_loop == "surprise":
            description["signal"] = None if self.signal is None else dataclasses.asdict(self.signal)
        return description

    def validate(self, parameter_names: Sequence[str]) -> None:
        """Raises ValueError naming the bad field."""
        if not self.families:
            raise ValueError("DeployableConfig.families must name at least one family")
        labels = [family.label for family in self.families]
        if len(set(labels)) != len(labels) or "" in labels:
            raise ValueError(f"DeployableConfig.families labels must be unique, got {labels}")
        for index, family in enumerate(self.families):
            family.validate(f"DeployableConfig.families[{index}]", parameter_names)
        if not any(family.weight > 0 for family in self.families):
            raise ValueError("DeployableConfig.families: at least one weight must be > 0")
        check_count(
            "DeployableConfig",
            environments_per_episode=self.environments_per_episode,
            trials=self.trials,
            detection_trials=self.detection_trials,
        )
        if self.safety_trials is not None and not (
            isinstance(self.safety_trials, int) and self.safety_trials >= self.trials
        ):
            raise ValueError(
                f"DeployableConfig.safety_trials must be null or an integer >= trials "
                f"({self.trials}), got {self.safety_trials!r}"
            )
        if self.signal is not None:
            self.signal.validate()
        if self.switch_loop not in LOOPS:
            raise ValueError(
                f"DeployableConfig.switch_loop must be one of {sorted(LOOPS)}, got "
                f"{self.switch_loop!r}"
            )
        self.forecast.validate()
        self.hand_back.validate()
        self.objective.validate()
        self.certification.validate()
        self.rules.validate()
        if isinstance(self.expert_model, IdentifiedModel):
            self.expert_model.validate()

    def mixture(
        self, expert_knows: bool, novel_objects: NovelObjectConfig | None = None
    ) -> DisturbanceMixture:
        """The families with a positive weight, drawn by weight."""
        return DisturbanceMixture(
            tuple(
                (f.weight, f.family(expert_knows, novel_objects))
                for f in self.families
                if f.weight > 0
            )
        )
