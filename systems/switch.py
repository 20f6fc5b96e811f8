"""The uncertainty switch: hands control from the learned policy to the MPC expert.

``UncertaintySwitch`` compares one of the policy's uncertainties (total by default, or epistemic
or aleatoric) with a threshold. Once armed (from ``arm_time`` on, the disturbance time ``t'`` of
Algorithm 2), an uncertainty above the threshold hands control to the expert. By default the
switch latches (the paper's): the expert drives for the rest of the episode. With a
``HandBackConfig`` it hands control back once the signal has stayed at or below a stricter
level, ``margin * threshold``, for ``dwell`` seconds (the two risk thresholds of ThriftyDAgger,
Hoque et al. 2021, and LazyDAgger's hysteresis, Hoque et al. 2021); it counts its take-overs
and hand-backs. A non-finite learner control or uncertainty hands over at once, armed or not,
and blocks any hand-back, so a non-finite control never reaches the plant.

Timing. The decision is a periodic discrete update (the control period): at ``t_k`` the switch
reads the policy's outputs of the previous tick and latches. Its ``handover_request`` output is
a direct-feedthrough preview of that decision, which the expert's ``enable`` input reads so that
the expert solves at the very tick the switch latches: the expert's fresh control is in force
from ``t_k`` on, never a stale one. ``mode`` (0 learner, 1 expert) and ``control`` follow the
latched state; ``control`` is a direct feedthrough of the two control inputs.

The threshold and the arming time are numeric parameters of the context, so CEM sets them per
rollout without rebuilding the diagram (``set_threshold``, ``set_arm_time``).

Controls of any size. The plant takes ``num_controls`` controls; the learner may supply only
some of them (``learned_controls``, e.g. the rally car's steering) while the expert supplies the
rest (its throttle) throughout. While the learner drives, ``control`` is the expert's vector
with the learned entries replaced by the learner's; once the expert takes over, it is the
expert's. Where the expert supplies any control while the learner drives, ``handover_request``
stays 1 so the expert solves every tick.
"""

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

UNCERTAINTY_NAMES = ("total", "epistemic", "aleatoric")
"""Order of the entries of the ``uncertainty`` port."""

LEARNER, EXPERT = 0.0, 1.0
"""Values of the ``mode`` output."""


@dataclasses.dataclass
class HandBackConfig:
    """When the expert hands control back to the learner.

    Attributes:
        margin: Hand back once the signal is at most ``margin * threshold`` (below 1: a
            stricter level than the take-over's).
        dwell: ... for this long without a break (s).
    """

    margin: float = 0.5
    dwell: float = 0.2  # ten ticks at 50 Hz

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        if not (math.isfinite(self.margin) and 0 <= self.margin <= 1):
            raise ValueError(f"HandBackConfig.margin must lie in [0, 1], got {self.margin}")
        if not (math.isfinite(self.dwell) and self.dwell >= 0):
            raise ValueError(f"HandBackConfig.dwell must be finite and >= 0, got {self.dwell}")


@dataclasses.dataclass
class SwitchConfig:
    """Settings of the uncertainty switch.

    Attributes:
        period: Decision period (s), the control period.
        uncertainty: Which uncertainty is compared: ``total``, ``epistemic`` or ``aleatoric``.
        threshold: Default threshold (a context parameter; CEM overrides it per rollout).
        arm_time: Default time (s) from which the threshold is applied (a context parameter).
        force_limit: Bound on the output control (N).
        hand_back: When control returns to the learner (``None``: never, the switch latches).
    """

    period: float = 0.02  # the policy and the expert run at 50 Hz
    uncertainty: str = "total"  # the paper compares the total predictive variance
    threshold: float = math.inf  # never hands over on uncertainty until a threshold is set
    arm_time: float = 0.0  # armed from the start unless told otherwise
    force_limit: float = 10.0  # Gym force_mag
    hand_back: HandBackConfig | None = None  # the paper's switch latches

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        if not (math.isfinite(self.period) and self.period > 0):
            raise ValueError(f"SwitchConfig.period must be finite and > 0, got {self.period}")
        if self.uncertainty not in UNCERTAINTY_NAMES:
            raise ValueError(
                f"SwitchConfig.uncertainty must be one of {UNCERTAINTY_NAMES}, "
                f"got {self.uncertainty!r}"
            )
        if math.isnan(self.threshold) or self.threshold < 0:
            raise ValueError(f"SwitchConfig.threshold must be >= 0, got {self.threshold}")
        if not math.isfinite(self.arm_time) or self.arm_time < 0:
            raise ValueError(f"SwitchConfig.arm_time must be finite and >= 0, got {self.arm_time}")
        if not (math.isfinite(self.force_limit) and self.force_limit > 0):
            raise ValueError("SwitchConfig.force_limit must be finite and > 0")
        if self.hand_back is not None:
            self.hand_back.validate()


def _learned_controls(num_controls: int, learned: Sequence[int] | None) -> tuple[int, ...]:
    """The learned controls' indices, checked against ``num_controls``."""
    if not (isinstance(num_controls, int) and num_controls >= 1):
        raise ValueError(f"num_controls must be an integer >= 1, got {num_controls!r}")
    if learned is None:
        return tuple(range(num_controls))
    learned = tuple(int(index) for index in learned)
    if not learned or len(set(learned)) != len(learned):
        raise ValueError(f"learned_controls must name distinct controls, got {list(learned)}")
    if not all(0 <= index < num_controls for index in learned):
        raise ValueError(
            f"learned_controls {list(learned)} must lie in 0..{num_controls - 1} "
            f"(the plant's {num_controls} controls)"
        )
    return learned


class UncertaintySwitch(LeafSystem):
    """Learner-to-expert hand-over on predictive uncertainty, latched for the episode or
    handed back (``SwitchConfig.hand_back``).

    Input ports: ``learner_control`` (the learned controls' count), ``expert_control``
    (``num_controls``), ``uncertainty`` (3: total, epistemic, aleatoric). Output ports:
    ``control`` (``num_controls``), ``mode`` (1: 0 learner, 1 expert), ``handover_request`` (1:
    the decision the next tick will latch; wire it to the expert's ``enable``),
    ``learner_enable`` (1: 1 while the learner drives; wire it to the policy's ``enable`` so the
    policy stops sampling once it no longer drives; with a hand-back it previews the tick's
    decision, so the policy's control is fresh on the tick it gets control back),
    ``observation_enable`` (1: 0 once the learner can never drive again, i.e. after a latched
    take-over; always 1 with a hand-back, whose learner needs a fresh observation when it
    returns; wire it to the observation's ``enable`` so a camera stops rendering frames
    nobody reads). Numeric parameters: ``[threshold, arm_time]``.

    Args:
        config: Period, compared uncertainty, default threshold and arming time, force limit.
        num_controls: The plant's controls (the expert's and the output's size).
        learned_controls: Which of them the learner supplies, in its output's order (default:
            all, in order).
    """

    def __init__(
        self,
        config: SwitchConfig | None = None,
        num_controls: int = 1,
        learned_controls: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        self.config = SwitchConfig() if config is None else config
        self.config.validate()
        self._learned = _learned_controls(num_controls, learned_controls)
        self._expert_always = len(self._learned) < num_controls
        self._index = UNCERTAINTY_NAMES.index(self.config.uncertainty)
        self._learner_port = self.DeclareVectorInputPort("learner_control", len(self._learned))
        self._expert_port = self.DeclareVectorInputPort("expert_control", num_controls)
        self._uncertainty_port = self.DeclareVectorInputPort("uncertainty", 3)
        self._parameter_index = self.DeclareNumericParameter(
            BasicVector([self.config.threshold, self.config.arm_time])
        )
        # [mode, handover_time, calm ticks, take-overs, hand-backs]; handover_time is nan until
        # the first take-over.
        self._mode_index = self.DeclareDiscreteState(np.array([LEARNER, np.nan, 0.0, 0.0, 0.0]))
        hand_back = self.config.hand_back
        self._dwell_ticks = (
            0 if hand_back is None else max(1, int(round(hand_back.dwell / self.config.period)))
        )
        self.DeclarePeriodicDiscreteUpdateEvent(self.config.period, 0.0, self._update)
        self.DeclareVectorOutputPort(
            "control",
            num_controls,
            self._calc_control,
            prerequisites_of_calc={
                self.discrete_state_ticket(self._mode_index),
                self._learner_port.ticket(),
                self._expert_port.ticket(),
            },
        )
        self.DeclareVectorOutputPort(
            "mode",
            1,
            lambda context, output: output.SetAtIndex(0, self._latched(context)),
            prerequisites_of_calc={self.discrete_state_ticket(self._mode_index)},
        )
        self.DeclareVectorOutputPort(
            "handover_request",
            1,
            self._calc_request,
            prerequisites_of_calc={self.all_sources_ticket()},
        )
        self.DeclareVectorOutputPort(
            "observation_enable",
            1,
            lambda context, output: output.SetAtIndex(
                0, 1.0 if hand_back is not None else 1.0 - self._latched(context)
            ),
            prerequisites_of_calc={self.discrete_state_ticket(self._mode_index)},
        )
        if hand_back is None:
            self.DeclareVectorOutputPort(
                "learner_enable",
                1,
                lambda context, output: output.SetAtIndex(0, 1.0 - self._latched(context)),
                prerequisites_of_calc={self.discrete_state_ticket(self._mode_index)},
            )
        else:
            self.DeclareVectorOutputPort(
                "learner_enable",
                1,
                lambda context, output: output.SetAtIndex(
                    0, float(self._next_mode(context)[0] == LEARNER)
                ),
                prerequisites_of_calc={self.all_sources_ticket()},
            )

    # -- ports and parameters ---------------------------------------------------------------

    def get_learner_control_input_port(self):
        """The learned policy's control."""
        return self._learner_port

    def get_expert_control_input_port(self):
        """The expert's control."""
        return self._expert_port

    @property
    def learned_controls(self) -> tuple[int, ...]:
        """The controls the learner supplies (indices into ``control``)."""
        return self._learned

    @property
    def uncertainty_index(self) -> int:
        """The entry of the ``uncertainty`` input the threshold is compared with."""
        return self._index

    def get_uncertainty_input_port(self):
        """The policy's ``[total, epistemic, aleatoric]`` uncertainty."""
        return self._uncertainty_port

    def set_threshold(self, context, threshold: float) -> None:
        """Sets the hand-over threshold in ``context``."""
        if math.isnan(threshold) or threshold < 0:
            raise ValueError(f"threshold must be >= 0, got {threshold}")
        context.get_mutable_numeric_parameter(self._parameter_index).SetAtIndex(0, threshold)

    def set_arm_time(self, context, arm_time: float) -> None:
        """Sets the time (s) from which the threshold is applied."""
        if not math.isfinite(arm_time) or arm_time < 0:
            raise ValueError(f"arm_time must be finite and >= 0, got {arm_time}")
        context.get_mutable_numeric_parameter(self._parameter_index).SetAtIndex(1, arm_time)

    def get_threshold(self, context) -> float:
        """The threshold in ``context``."""
        return float(context.get_numeric_parameter(self._parameter_index).GetAtIndex(0))

    def get_arm_time(self, context) -> float:
        """The arming time in ``context``."""
        return float(context.get_numeric_parameter(self._parameter_index).GetAtIndex(1))

    def handover_time(self, context) -> float:
        """When the switch first handed control to the expert (nan if it has not)."""
        return float(context.get_discrete_state(self._mode_index).GetAtIndex(1))

    def takeovers(self, context) -> int:
        """How often the expert took control."""
        return int(context.get_discrete_state(self._mode_index).GetAtIndex(3))

    def handbacks(self, context) -> int:
        """How often the learner got control back."""
        return int(context.get_discrete_state(self._mode_index).GetAtIndex(4))

    # -- computations -----------------------------------------------------------------------

    def _latched(self, context) -> float:
        return float(context.get_discrete_state(self._mode_index).GetAtIndex(0))

    def _wants_expert(self, context) -> bool:
        """Whether the current inputs call for the expert (before latching)."""
        learner = self._learner_port.Eval(context)
        uncertainty = self._uncertainty_port.Eval(context)
        if not (np.all(np.isfinite(learner)) and np.all(np.isfinite(uncertainty))):
            return True  # safety first: armed or not
        if context.get_time() < self.get_arm_time(context):
            return False
        return bool(uncertainty[self._index] > self.get_threshold(context))

    def _calm(self, context) -> bool:
        """The inputs are finite and the signal is at the hand-back level or below."""
        learner = self._learner_port.Eval(context)
        uncertainty = self._uncertainty_port.Eval(context)
        if not (np.all(np.isfinite(learner)) and np.all(np.isfinite(uncertainty))):
            return False
        threshold = self.get_threshold(context)
        if threshold <= 0:
            return False  # threshold 0: the expert drives throughout
        return bool(uncertainty[self._index] <= self.config.hand_back.margin * threshold)

    def _next_mode(self, context) -> tuple[float, float]:
        """``(mode, calm ticks)`` after this tick's update."""
        if self._latched(context) != EXPERT:
            return (EXPERT if self._wants_expert(context) else LEARNER), 0.0
        if self.config.hand_back is None or not self._calm(context):
            return EXPERT, 0.0
        calm = context.get_discrete_state(self._mode_index).GetAtIndex(2) + 1.0
        return (LEARNER, 0.0) if calm >= self._dwell_ticks else (EXPERT, calm)

    def _calc_request(self, context, output) -> None:
        request = self._expert_always or self._next_mode(context)[0] == EXPERT
        output.SetAtIndex(0, EXPERT if request else LEARNER)

    def _calc_control(self, context, output) -> None:
        expert = np.array(self._expert_port.Eval(context), dtype=float)
        value = expert.copy()
        if self._latched(context) != EXPERT:
            value[list(self._learned)] = self._learner_port.Eval(context)
        # A non-finite entry is only reachable before the first tick latches a non-finite
        # learner control: the expert's output is then the best finite value there is, else 0.
        value = np.where(np.isfinite(value), value, np.where(np.isfinite(expert), expert, 0.0))
        limit = self.config.force_limit
        output.SetFromVector(np.clip(value, -limit, limit))

    def _update(self, context, discrete_state) -> EventStatus:
        mode, calm = self._next_mode(context)
        _, first, _, takeovers, handbacks = context.get_discrete_state(self._mode_index).value()
        latched = self._latched(context)
        if mode == EXPERT and latched != EXPERT:
            takeovers += 1.0
            first = context.get_time() if math.isnan(first) else first
        elif mode == LEARNER and latched == EXPERT:
            handbacks += 1.0
        discrete_state.get_mutable_vector(self._mode_index).SetFromVector(
            [mode, first, calm, takeovers, handbacks]
        )
        return EventStatus.Succeeded()
