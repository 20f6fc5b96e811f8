"""Predicted recoverability: the learner keeps control while the expert could still take over.

Model predictive shielding (Bastani et al. 2021) and predictive safety filters (Wabersich and
Zeilinger 2021) let a learned policy act while a forecast says a backup controller could still
recover from where it leads. ``RecoverabilityMonitor`` sits in the hybrid loop's signal slot
(between the policy and the switch) and, every ``check_every`` ticks, rolls the learner's mean
policy forward through the model the expert plans with (its ``planning_parameters``: told, or
identified online, or nominal) over ``horizon`` seconds (``systems.forecast``, compiled). Its
output is the forecast's risk: how close the forecast, widened by a tube, comes to the task's
limits, the stopping point of the cart on its rail among them (1: the tube touches a limit).
The switch compares it with its threshold, which CEM learns and Learn-then-Test certifies.

The tube is what model mismatch does. Every tick the monitor measures the one-step residual of
its model, ``|x_k - (x_{k-1} + h f(x_{k-1}, u_{k-1}))|`` per coordinate (angles wrapped), and
tracks its ``1 - alpha`` quantile online with the quantile tracker of conformal PID control
(Angelopoulos, Candes and Tibshirani 2023; the online form of adaptive conformal prediction,
Gibbs and Candes 2021): ``q <- q + eta (1[e > q] - alpha)``, with a step ``eta`` proportional
to the larger of ``e`` and ``q`` (``tube_rate``), so a residual far above the tube widens it at
once and a tube that covers decays by ``1 - tube_rate * alpha`` a tick. The tube round the
forecast grows by that quantile a step over the first ``tube_steps`` steps, the ticks the
expert's model stays wrong (an identifier corrects it within a few), and then holds.
``residual_floor`` is the split-conformal quantile of nominal residuals, below which the tube
does not shrink. A change the expert's model already knows leaves the residuals at the floor
(the learner keeps control where its forecast is safe); a change nobody reported widens the
tube, by as much as its residuals, until the expert's identifier has caught up.

Ports: inputs ``state`` (n), ``control`` (m, the control the plant received), ``uncertainty``
(3, the policy's) and optional ``model_parameters`` (p: the expert's ``planning_parameters``;
unconnected: the model's nominal ones). Outputs ``uncertainty`` (3: the risk in every entry, nan
where the policy's uncertainty is not finite, so the switch hands over) and ``signals`` (3: the
policy's total uncertainty, the one-step surprise ``max_i e_i / h`` and the tube's largest
radius). A numeric parameter ``episode_end`` (s; ``inf``: none) adds the task's terminal limits
at the end: once the end is within the horizon plus ``recovery_time``, the forecast runs to it,
and the learner keeps control only while it is forecast to meet them there (else the expert
takes over with at least ``recovery_time`` left). The monitor never reads ``t'``.
"""

import dataclasses
import math
import time

import numpy as np
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from systems.forecast import (
    StateLimit,
    forecast_risk,
    forecast_states,
    limit_arrays,
    network_arrays,
)
from systems.learning.mean_network import MeanNetwork
from systems.observation import wrap_angle
from systems.plants.model import DynamicsModel
from systems.validation import check_count, check_positive, check_probability


@dataclasses.dataclass
class ForecastConfig:
    """Settings of the recoverability monitor.

    Attributes:
        horizon: How far the learner is forecast (s).
        check_every: Control ticks between forecasts (the risk holds in between).
        tube: Widen the forecast by the residuals' tube (``False``: model predictive shielding
            on the point forecast).
        alpha: The tube's miscoverage: the residual quantile it tracks is ``1 - alpha``.
        tube_rate: The tracker's step as a fraction of the residual's scale.
        residual_floor: The smallest tube radius per step (the state's units).
        tube_steps: The ticks a one-step error accumulates over: how long the model the
            expert plans with stays wrong once the plant changes. An identifying expert's
            settles within a few ticks of motion (the default); for a model nobody corrects
            (nominal, or a stale told one) set the horizon's ticks.
        recovery_time: How long the expert needs to reach the terminal limits from anywhere
            a learner leaves it (s). Once the episode's end is within ``horizon`` plus this,
            the forecast runs to the end and the terminal limits hold there, where the task
            judges success: a learner forecast to miss them hands over while the expert still
            has at least this long.
        path_limits: Limits at every forecast step.
        terminal_limits: The task's success test.
        largest_threshold: The largest threshold a study may learn for this signal: above 1 a
            switch would leave the learner in control of a forecast that breaks a limit.
    """

    horizon: float = 1.0  # 50 ticks: the stopping distance of a fast cart and some
    check_every: int = 5  # 10 forecasts a second
    tube: bool = True
    alpha: float = 0.1
    tube_rate: float = 1.0  # a covered tick shrinks the tube by 10%
    residual_floor: float = 1e-6  # nominal residuals of an exact model are rounding
    tube_steps: int = 5  # the identifier settles within about three ticks of motion
    recovery_time: float = 1.5  # the cart-pole expert swings up from rest in 1.5-1.6 s
    path_limits: list[StateLimit] = dataclasses.field(default_factory=list)
    terminal_limits: list[StateLimit] = dataclasses.field(default_factory=list)
    largest_threshold: float = 1.0  # the tube touches a limit

    def validate(self, num_states: int | None = None) -> None:
        """Raises ValueError naming the bad field."""
        owner = "ForecastConfig"
        check_positive(
            owner,
            horizon=self.horizon,
            tube_rate=self.tube_rate,
            largest_threshold=self.largest_threshold,
        )
        if not (math.isfinite(self.recovery_time) and self.recovery_time >= 0):
            raise ValueError(f"{owner}.recovery_time must be finite and >= 0")
        check_count(owner, check_every=self.check_every, tube_steps=self.tube_steps)
        check_probability(owner, alpha=self.alpha)
        if not (math.isfinite(self.residual_floor) and self.residual_floor >= 0):
            raise ValueError(f"{owner}.residual_floor must be finite and >= 0")
        if num_states is not None:
            for name in ("path_limits", "terminal_limits"):
                for index, limit in enumerate(getattr(self, name)):
                    limit.validate(f"{owner}.{name}[{index}]", num_states)


class RecoverabilityMonitor(LeafSystem):
    """The forecast's risk as the switching signal (see the module).

    Args:
        model: The expert's plant model (``compiled_dynamics`` required).
        network: The learner's mean policy (its inputs: ``angle_features`` of the state).
        period: The control period ``h`` (s).
        config: Horizon, cadence, tube and limits.
        force_limit: The bound on every control (the switch's).
    """

    def __init__(
        self,
        model: DynamicsModel,
        network: MeanNetwork,
        period: float,
        config: ForecastConfig,
        force_limit: float,
    ) -> None:
        super().__init__()
        check_positive("RecoverabilityMonitor", period=period, force_limit=force_limit)
        n, m = model.num_states, model.num_controls
        config.validate(n)
        if getattr(model, "compiled_dynamics", None) is None:
            raise ValueError("RecoverabilityMonitor needs a model with compiled_dynamics")
        if network.num_inputs != n + len(model.angle_indices) or network.num_controls != m:
            raise ValueError(
                f"RecoverabilityMonitor: the network maps {network.num_inputs} features to "
                f"{network.num_controls} controls; the model has {n} states "
                f"({len(model.angle_indices)} angles) and {m} controls"
            )
        self.config, self.period, self.model = config, float(period), model
        self._network = network_arrays(network)
        self._angles = np.zeros(n, dtype=np.bool_)
        self._angles[list(model.angle_indices)] = True
        self._path = limit_arrays(config.path_limits)
        self._terminal = limit_arrays(config.terminal_limits)
        self._steps = max(1, int(round(config.horizon / self.period)))
        self._reach = self._steps + int(round(config.recovery_time / self.period))
        self._bound = float(force_limit)
        self._nominal = np.asarray(model.default_parameters(), dtype=float)
        p = self._nominal.size
        self.update_ms: list[float] = []  # every tick's update (wall clock)
        self.forecast_ms: list[float] = []  # the forecasts' part of the ticks that forecast
        self._state_port = self.DeclareVectorInputPort("state", n)
        self._control_port = self.DeclareVectorInputPort("control", m)
        self._uncertainty_port = self.DeclareVectorInputPort("uncertainty", 3)
        self._parameters_port = self.DeclareVectorInputPort("model_parameters", p)
        self._end_index = self.DeclareNumericParameter(BasicVector([math.inf]))
        # [previous state (n), has previous (1), previous parameters (p), tube radius (n),
        #  risk (1), surprise (1), ticks since the last forecast (1)]
        self._layout = {"previous": 0, "has": n, "parameters": n + 1, "radius": n + 1 + p}
        self._layout |= {"risk": 2 * n + 1 + p, "surprise": 2 * n + 2 + p, "ticks": 2 * n + 3 + p}
        initial = np.zeros(2 * n + 4 + p)
        initial[self._layout["radius"] : self._layout["radius"] + n] = config.residual_floor
        initial[self._layout["ticks"]] = config.check_every  # forecast on the first tick
        self._index = self.DeclareDiscreteState(BasicVector(initial))
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, 0.0, self._update)
        self.DeclareForcedDiscreteUpdateEvent(self._update)
        tickets = {self.discrete_state_ticket(self._index), self._uncertainty_port.ticket()}
        self.DeclareVectorOutputPort(
            "uncertainty", 3, self._calc_uncertainty, prerequisites_of_calc=tickets
        )
        self.DeclareVectorOutputPort(
            "signals", 3, self._calc_signals, prerequisites_of_calc=tickets
        )

    # -- ports and parameters ---------------------------------------------------------------

    def get_model_parameters_input_port(self):
        """The parameters the expert plans with (its ``planning_parameters``)."""
        return self._parameters_port

    def set_episode_end(self, context, end: float) -> None:
        """The episode's end (s; ``inf``: none), where the terminal limits apply."""
        if math.isnan(end) or end < 0:
            raise ValueError(f"episode_end must be >= 0 (or inf), got {end}")
        context.get_mutable_numeric_parameter(self._end_index).SetAtIndex(0, end)

    def _slot(self, context, name: str, size: int = 1) -> np.ndarray:
        start = self._layout[name]
        return context.get_discrete_state(self._index).get_value()[start : start + size]

    def risk(self, context) -> float:
        """The last forecast's risk."""
        return float(self._slot(context, "risk")[0])

    def tube_radius(self, context) -> np.ndarray:
        """The tube's growth per step, per state coordinate."""
        return self._slot(context, "radius", self.model.num_states).copy()

    def planning_parameters(self, context) -> np.ndarray:
        """The model parameters the forecasts use (the input, else the nominal ones)."""
        if self._parameters_port.HasValue(context):
            return np.asarray(self._parameters_port.Eval(context), dtype=float)
        return self._nominal

    def forecast(
        self, context, state: np.ndarray | None = None, steps: int | None = None
    ) -> np.ndarray:
        """The learner's forecast from ``state`` (default: the input) with this context's
        parameters, ``steps`` ticks (default: the horizon's): ``(steps + 1, n)``."""
        state = self._state_port.Eval(context) if state is None else state
        x0 = np.ascontiguousarray(state, dtype=float)
        parameters = np.ascontiguousarray(self.planning_parameters(context))
        return forecast_states(
            self.model.compiled_dynamics,
            parameters,
            self.period,
            x0,
            self._steps if steps is None else steps,
            self._angles,
            self._bound,
            self._network,
        )

    def point_risk(self, context, state: np.ndarray) -> float:
        """The risk of the forecast from ``state`` without the tube or the episode's end."""
        states = self.forecast(context, state)
        zero = np.zeros(self.model.num_states)
        steps = self._steps
        terminal = self._terminal
        return float(forecast_risk(states, zero, self._path, terminal, steps + 1, steps, 0))

    # -- the update -------------------------------------------------------------------------

    def _residual(self, context, state, stored) -> np.ndarray:
        """The one-step residual per coordinate (``inf`` where nothing can be predicted)."""
        n = self.model.num_states
        if stored[self._layout["has"]] < 0.5:
            return np.zeros(n)
        control = np.asarray(self._control_port.Eval(context), dtype=float)
        previous = stored[:n]
        start = self._layout["parameters"]
        parameters = stored[start : start + self._nominal.size]
        if not (np.all(np.isfinite(state)) and np.all(np.isfinite(control))):
            return np.full(n, math.inf)
        with np.errstate(over="ignore", invalid="ignore"):
            derivative = self._derivative(previous, control, parameters)
            error = state - (previous + self.period * derivative)
            error[list(self.model.angle_indices)] = wrap_angle(
                error[list(self.model.angle_indices)]
            )
        error = np.abs(error)
        return np.where(np.isfinite(error), error, math.inf)

    def _derivative(self, state, control, parameters) -> np.ndarray:
        """``f(x, u)`` at the given parameters (the model's float path where it has one)."""
        fast = getattr(self.model, "float_dynamics", None)
        if fast is not None:
            return np.array(fast(state.tolist(), control.tolist(), parameters.tolist()))
        return np.asarray(self.model.dynamics(state, control, parameters), dtype=float)

    def _track(self, radius: np.ndarray, residual: np.ndarray) -> np.ndarray:
        """One step of the quantile tracker, per coordinate."""
        config = self.config
        if not config.tube:
            return radius
        missed = (residual > radius).astype(float)
        step = config.tube_rate * np.maximum(residual, radius)
        with np.errstate(invalid="ignore"):
            updated = radius + step * (missed - config.alpha)
        return np.maximum(np.where(np.isfinite(updated), updated, math.inf), config.residual_floor)

    def _risk(self, context, state, radius, ticks) -> tuple[float, float]:
        """``(risk, ticks)``: a fresh forecast's risk when one is due, else the held one."""
        if ticks + 1 < self.config.check_every:
            return self.risk(context), ticks + 1
        if not (np.all(np.isfinite(state)) and np.all(np.isfinite(radius))):
            return math.inf, 0
        start = time.perf_counter()
        steps, terminal_from, last = self.forecast_span(context)
        states = self.forecast(context, state, steps)
        tube = radius if self.config.tube else np.zeros_like(radius)
        risk = forecast_risk(
            states, tube, self._path, self._terminal, terminal_from, last, self.config.tube_steps
        )
        self.forecast_ms.append((time.perf_counter() - start) * 1e3)
        return float(risk), 0

    def forecast_span(self, context) -> tuple[int, int, int]:
        """``(steps, terminal_from, last)`` at this context's time: the forecast's ticks, the
        step the terminal limits hold at (beyond ``last``: none) and the last step that
        counts. The horizon's ticks while the episode's end is further than the horizon plus
        ``recovery_time``; then to the end, where the terminal limits hold."""
        end = context.get_numeric_parameter(self._end_index).GetAtIndex(0)
        remaining = (end - context.get_time()) / self.period
        if not math.isfinite(end) or remaining > self._reach:
            return self._steps, self._steps + 1, self._steps
        to_end = max(0, int(round(remaining)))
        return max(1, to_end), to_end, to_end

    def _update(self, context, discrete_state) -> EventStatus:
        start = time.perf_counter()
        n, layout = self.model.num_states, self._layout
        stored = context.get_discrete_state(self._index).get_value()
        state = np.asarray(self._state_port.Eval(context), dtype=float)
        residual = self._residual(context, state, stored)
        radius = self._track(stored[layout["radius"] : layout["radius"] + n], residual)
        risk, ticks = self._risk(context, state, radius, stored[layout["ticks"]])
        surprise = float(np.max(residual)) / self.period
        updated = np.concatenate(
            [state, [1.0], self.planning_parameters(context), radius, [risk, surprise, ticks]]
        )
        discrete_state.get_mutable_vector(self._index).SetFromVector(updated)
        self.update_ms.append((time.perf_counter() - start) * 1e3)
        return EventStatus.Succeeded()

    def _calc_uncertainty(self, context, output) -> None:
        policy = np.asarray(self._uncertainty_port.Eval(context), dtype=float)
        finite = np.all(np.isfinite(policy)) and np.all(policy >= 0)
        risk = self.risk(context) if finite else math.nan  # nan: the switch hands over
        output.SetFromVector([risk, risk, risk])

    def _calc_signals(self, context, output) -> None:
        policy = float(self._uncertainty_port.Eval(context)[0])
        surprise = float(self._slot(context, "surprise")[0])
        output.SetFromVector([policy, surprise, float(np.max(self.tube_radius(context)))])
