"""A switching signal that reacts to the dynamics: the expert model's one-step surprise.

The learner's MC-dropout variance reacts to unfamiliar states, not to a changed plant whose
states still look familiar. The expert has a model, so a change of the plant shows at once as
surprise: at each control tick ``t_k`` the model predicts the state from the previous tick's
state and the control applied since, ``x_hat_k = x_{k-1} + h f(x_{k-1}, u_{k-1})`` (one explicit
Euler step of the control period ``h``, the integration the cart-pole plant itself uses), and
the surprise is the largest unexplained rate of change,
``max_i |x_k,i - x_hat_k,i| / h`` (angles wrapped): for the cart-pole the unexplained
acceleration of the cart (m/s^2) or the pole (rad/s^2) when the velocities differ.

``ModelSurpriseSignal`` sits between the policy and the switch with the same ``uncertainty``
port conventions (3 entries: total, epistemic, aleatoric). With ``compare: combined`` each
entry is the larger of the policy's entry divided by ``policy_scale`` and the surprise divided
by ``surprise_scale`` (the aleatoric entry keeps the policy's alone: a model mismatch is
epistemic); with ``compare: policy`` it passes the policy's entries on, divided by
``policy_scale``, and the surprise is only measured (``signals``). A non-finite input gives a
non-finite output, so the switch hands over.

Input ports: ``state`` (n), ``control`` (m: the control the plant received, e.g. the switch's
``control``), ``uncertainty`` (3: the policy's). Output ports: ``uncertainty`` (3, what the
switch compares), ``signals`` (2: the scaled policy total and the scaled surprise, for logs).
"""

import dataclasses
import math

import numpy as np
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from systems.observation import wrap_angle
from systems.plants.model import DynamicsModel
from systems.validation import check_choice, check_positive

SIGNAL_COMPARISONS = ("combined", "policy")
"""Values of ``ModelSurpriseConfig.compare``."""


@dataclasses.dataclass
class ModelSurpriseConfig:
    """Settings of the model-surprise signal.

    Attributes:
        policy_scale: The policy's uncertainties are divided by this (e.g. a held-out quantile
            of its total variance, so that 1 is "as uncertain as the familiar states get").
        surprise_scale: The surprise is divided by this (its unit: the state's units per
            second; for the cart-pole m/s^2 and rad/s^2).
        compare: What the ``uncertainty`` output carries: ``combined`` (the larger of the
            scaled policy uncertainty and the scaled surprise) or ``policy`` (the scaled policy
            uncertainty alone; the surprise is still measured).
    """

    policy_scale: float = 1.0  # the policy's own unit (the cart-pole's: N^2)
    surprise_scale: float = 1e-3  # 1 m/s^2 unexplained counts as 1000 N^2 of variance
    compare: str = "combined"

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        check_choice("ModelSurpriseConfig", "compare", self.compare, SIGNAL_COMPARISONS)
        check_positive(
            "ModelSurpriseConfig",
            policy_scale=self.policy_scale,
            surprise_scale=self.surprise_scale,
        )


class ModelSurpriseSignal(LeafSystem):
    """The policy's uncertainty combined with the model's one-step surprise (see the module).

    Args:
        model: The plant model (the expert's), with its nominal parameters.
        period: The control period ``h`` (s): one prediction per tick.
        config: Scales and what the ``uncertainty`` output carries.
    """

    def __init__(
        self, model: DynamicsModel, period: float, config: ModelSurpriseConfig | None = None
    ) -> None:
        super().__init__()
        check_positive("ModelSurpriseSignal", period=period)
        self.config = ModelSurpriseConfig() if config is None else config
        self.config.validate()
        self.period = float(period)
        self._model = model
        self._parameters = np.asarray(model.default_parameters(), dtype=float)
        n, m = model.num_states, model.num_controls
        self._angles = list(model.angle_indices)
        self._state_port = self.DeclareVectorInputPort("state", n)
        self._control_port = self.DeclareVectorInputPort("control", m)
        self._uncertainty_port = self.DeclareVectorInputPort("uncertainty", 3)
        # [previous state (n), has a previous state (1), surprise (1)].
        self._index = self.DeclareDiscreteState(BasicVector(np.zeros(n + 2)))
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, 0.0, self._update)
        self.DeclareForcedDiscreteUpdateEvent(self._update)  # a tick on demand (tests, tools)
        state_ticket = {self.discrete_state_ticket(self._index), self._uncertainty_port.ticket()}
        self.DeclareVectorOutputPort(
            "uncertainty", 3, self._calc_uncertainty, prerequisites_of_calc=state_ticket
        )
        self.DeclareVectorOutputPort(
            "signals", 2, self._calc_signals, prerequisites_of_calc=state_ticket
        )

    def get_state_input_port(self):
        """The plant's state."""
        return self._state_port

    def get_control_input_port(self):
        """The control the plant received over the last tick."""
        return self._control_port

    def get_uncertainty_input_port(self):
        """The policy's ``[total, epistemic, aleatoric]``."""
        return self._uncertainty_port

    def surprise(self, context) -> float:
        """The last tick's surprise (0 before the second tick)."""
        return float(context.get_discrete_state(self._index).GetAtIndex(self._model.num_states + 1))

    def predict(self, state: np.ndarray, control: np.ndarray) -> np.ndarray:
        """One explicit Euler step of the control period with the nominal parameters."""
        derivative = self._model.dynamics(state, control, self._parameters)
        return state + self.period * np.asarray(derivative, dtype=float)

    def _update(self, context, discrete_state) -> EventStatus:
        n = self._model.num_states
        stored = context.get_discrete_state(self._index).get_value()
        state = np.asarray(self._state_port.Eval(context), dtype=float)
        surprise = 0.0
        if stored[n] > 0:
            # The control input still holds what the plant received since the last tick.
            control = np.asarray(self._control_port.Eval(context), dtype=float)
            surprise = math.inf  # a non-finite state or control: nothing can be predicted
            if np.all(np.isfinite(state)) and np.all(np.isfinite(control)):
                with np.errstate(over="ignore", invalid="ignore"):
                    error = state - self.predict(stored[:n], control)
                    error[self._angles] = wrap_angle(error[self._angles])
                    surprise = float(np.max(np.abs(error))) / self.period
                if not math.isfinite(surprise):
                    surprise = math.inf
        discrete_state.get_mutable_vector(self._index).SetFromVector(
            np.concatenate([state, [1.0, surprise]])
        )
        return EventStatus.Succeeded()

    def _scaled(self, context) -> tuple[np.ndarray, float]:
        policy = np.asarray(self._uncertainty_port.Eval(context), dtype=float)
        policy = np.where(policy >= 0, policy, math.inf)  # nan or negative: no variance at all
        surprise = self.surprise(context) / self.config.surprise_scale
        return policy / self.config.policy_scale, surprise

    def _calc_uncertainty(self, context, output) -> None:
        policy, surprise = self._scaled(context)
        if self.config.compare == "policy":
            output.SetFromVector(policy)
            return
        # max(nan, s) is nan (the policy's entry comes first): a nan still hands over.
        output.SetFromVector([max(policy[0], surprise), max(policy[1], surprise), policy[2]])

    def _calc_signals(self, context, output) -> None:
        policy, surprise = self._scaled(context)
        output.SetFromVector([policy[0], surprise])
