"""The uncertainty switch: hands control from the learned policy to the MPC expert, and latches.

``UncertaintySwitch`` compares one of the policy's uncertainties (total by default, or epistemic
or aleatoric) with a threshold. Once armed (from ``arm_time`` on, the disturbance time ``t'`` of
Algorithm 2), an uncertainty above the threshold hands control to the expert for the rest of the
episode. A non-finite learner control or uncertainty hands over at once, armed or not, so a
non-finite control never reaches the plant.

Timing. The decision is a periodic discrete update (the control period): at ``t_k`` the switch
reads the policy's outputs of the previous tick and latches. Its ``handover_request`` output is
a direct-feedthrough preview of that decision, which the expert's ``enable`` input reads so that
the expert solves at the very tick the switch latches: the expert's fresh control is in force
from ``t_k`` on, never a stale one. ``mode`` (0 learner, 1 expert) and ``control`` follow the
latched state; ``control`` is a direct feedthrough of the two control inputs.

The threshold and the arming time are numeric parameters of the context, so CEM sets them per
rollout without rebuilding the diagram (``set_threshold``, ``set_arm_time``).
"""

import dataclasses
import math

import numpy as np
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

UNCERTAINTY_NAMES = ("total", "epistemic", "aleatoric")
"""Order of the entries of the ``uncertainty`` port."""

LEARNER, EXPERT = 0.0, 1.0
"""Values of the ``mode`` output."""


@dataclasses.dataclass
class SwitchConfig:
    """Settings of the uncertainty switch.

    Attributes:
        period: Decision period (s), the control period.
        uncertainty: Which uncertainty is compared: ``total``, ``epistemic`` or ``aleatoric``.
        threshold: Default threshold (a context parameter; CEM overrides it per rollout).
        arm_time: Default time (s) from which the threshold is applied (a context parameter).
        force_limit: Bound on the output control (N).
    """

    period: float = 0.02  # the policy and the expert run at 50 Hz
    uncertainty: str = "total"  # the paper compares the total predictive variance
    threshold: float = math.inf  # never hands over on uncertainty until a threshold is set
    arm_time: float = 0.0  # armed from the start unless told otherwise
    force_limit: float = 10.0  # Gym force_mag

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


class UncertaintySwitch(LeafSystem):
    """Learner-to-expert hand-over on predictive uncertainty, latched for the episode.

    Input ports: ``learner_control`` (1), ``expert_control`` (1), ``uncertainty`` (3: total,
    epistemic, aleatoric). Output ports: ``control`` (1), ``mode`` (1: 0 learner, 1 expert),
    ``handover_request`` (1: the decision the next tick will latch; wire it to the expert's
    ``enable``), ``learner_enable`` (1: 1 until the hand-over; wire it to the policy's
    ``enable`` so the policy stops sampling once it no longer drives). Numeric parameters:
    ``[threshold, arm_time]``.
    """

    def __init__(self, config: SwitchConfig | None = None) -> None:
        super().__init__()
        self.config = SwitchConfig() if config is None else config
        self.config.validate()
        self._index = UNCERTAINTY_NAMES.index(self.config.uncertainty)
        self._learner_port = self.DeclareVectorInputPort("learner_control", 1)
        self._expert_port = self.DeclareVectorInputPort("expert_control", 1)
        self._uncertainty_port = self.DeclareVectorInputPort("uncertainty", 3)
        self._parameter_index = self.DeclareNumericParameter(
            BasicVector([self.config.threshold, self.config.arm_time])
        )
        # [mode, handover_time]; handover_time is nan until the hand-over.
        self._mode_index = self.DeclareDiscreteState(np.array([LEARNER, np.nan]))
        self.DeclarePeriodicDiscreteUpdateEvent(self.config.period, 0.0, self._update)
        self.DeclareVectorOutputPort(
            "control",
            1,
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
            "learner_enable",
            1,
            lambda context, output: output.SetAtIndex(0, 1.0 - self._latched(context)),
            prerequisites_of_calc={self.discrete_state_ticket(self._mode_index)},
        )

    # -- ports and parameters ---------------------------------------------------------------

    def get_learner_control_input_port(self):
        """The learned policy's control."""
        return self._learner_port

    def get_expert_control_input_port(self):
        """The expert's control."""
        return self._expert_port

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
        """When the switch latched to the expert (nan if it has not)."""
        return float(context.get_discrete_state(self._mode_index).GetAtIndex(1))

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

    def _calc_request(self, context, output) -> None:
        request = self._latched(context) == EXPERT or self._wants_expert(context)
        output.SetAtIndex(0, EXPERT if request else LEARNER)

    def _calc_control(self, context, output) -> None:
        if self._latched(context) == EXPERT:
            value = self._expert_port.Eval(context)[0]
        else:
            value = self._learner_port.Eval(context)[0]
        if not math.isfinite(value):
            # Only reachable before the first tick latches a non-finite learner control: the
            # expert's output is then the best finite value there is, else no force.
            value = self._expert_port.Eval(context)[0]
            value = value if math.isfinite(value) else 0.0
        limit = self.config.force_limit
        output.SetAtIndex(0, min(max(value, -limit), limit))

    def _update(self, context, discrete_state) -> EventStatus:
        if self._latched(context) != EXPERT and self._wants_expert(context):
            discrete_state.get_mutable_vector(self._mode_index).SetFromVector(
                [EXPERT, context.get_time()]
            )
        return EventStatus.Succeeded()
