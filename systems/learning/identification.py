"""Online identification of a plant's parameters: ``OnlineParameterIdentifier``.

A Drake ``LeafSystem`` that, once per control period, pairs the state measured at the previous
tick with the control applied since and the state measured now, and updates a Gaussian
estimate of a model's base parameters (``systems.plants.model.LinearInParameters``: the
dynamics are linear in them, e.g. the cart-pole's manipulator-equation regressor) by recursive
least squares, which is Bayesian linear regression with prior ``N(b_nominal, P_0)``:

* rows ``Phi b = y`` from ``regressor(x_(k-1), (x_k - x_(k-1)) / h, u_(k-1))``, each with noise
  ``noise_std`` in the rows' units; the control is saturated at ``control_limit`` as the plant
  saturates it;
* the innovation's chi-square ``e' S^-1 e`` (``e = y - Phi b``, ``S = Phi P Phi' + sigma^2 I``)
  is the model's surprise: above ``surprise_threshold`` the plant has changed, so the estimate
  forgets (``P`` back to ``P_0``, the mean kept) and the surprising tick, which may straddle the
  change, is not learned from; no second reset comes within ``reset_holdoff`` ticks. A
  ``forgetting_factor`` below 1 also discounts old ticks steadily (``P`` never above ``P_0``);
* the estimate leaves as physical parameters (``model_parameters``, for
  ``DdpMpcController.get_model_parameters_input_port()``), clipped to ``parameter_range`` times
  the nominal ones, with their covariance (``J P J'``, ``J`` the Jacobian of the map from base
  to physical parameters).

Bad input never reaches the estimate: a tick whose state or control is not finite, or whose
state has an entry beyond ``measurement_limit`` (a saturated or absurd measurement), is skipped
and so is the difference that would span it; the estimate holds its last value and ``status``
says so. Ticks follow Drake's discrete-update semantics: at ``t_k`` the ``control`` input still
holds what the plant received over ``[t_(k-1), t_k)`` when the control comes from a system's
discrete state (the expert, the policy and the switch all hold theirs).

Ports: inputs ``state`` (n) and ``control`` (m, the control the plant received); outputs
``model_parameters`` (p), ``parameter_covariance`` (p * p, row-major) and ``status`` (4:
``STATUS_NAMES``). Everything lives in the context's discrete state, so contexts clone.
"""

import dataclasses
import math
import time

import numpy as np
from pydrake.systems.framework import EventStatus, LeafSystem

from systems.observation import wrap_angle
from systems.plants.model import LinearInParameters
from systems.validation import check_count, check_positive

STATUS_NAMES = ("held", "clipped", "surprise", "resets")
"""``status`` entries: the last tick was skipped for bad input (1/0); the physical estimate was
clipped to its range (1/0); the last tick's innovation chi-square; forgets so far."""


@dataclasses.dataclass
class IdentificationConfig:
    """Settings of ``OnlineParameterIdentifier`` (see the module).

    Attributes:
        noise_std: Each regressor row's noise (the rows' units; the cart-pole's N and N m).
        prior_relative_std: The prior's standard deviation of each base parameter, relative to
            its nominal value (``P_0``; also what a forget returns to).
        forgetting_factor: ``P`` is divided by it every tick (1: forget only when surprised).
        surprise_threshold: The innovation chi-square above which the estimate forgets.
        reset_holdoff: Ticks after a forget before the next may come.
        parameter_range: ``[low, high]``: the physical estimate stays within these multiples
            of the nominal parameters.
        measurement_limit: A state entry beyond this magnitude is a saturated measurement.
    """

    noise_std: float = 1e-3  # the Euler plant satisfies the rows to rounding
    prior_relative_std: float = 3.0  # wide: a cart of 0.05 kg is 20 times below nominal
    forgetting_factor: float = 1.0
    surprise_threshold: float = 30.0  # chi-square of 2 rows: p ~ 3e-7 without a change
    reset_holdoff: int = 10  # 0.2 s at 50 Hz: time to identify before the next forget
    parameter_range: list[float] = dataclasses.field(default_factory=lambda: [0.02, 50.0])
    measurement_limit: float = 1e3

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        owner = "IdentificationConfig"
        check_positive(
            owner,
            noise_std=self.noise_std,
            prior_relative_std=self.prior_relative_std,
            surprise_threshold=self.surprise_threshold,
            measurement_limit=self.measurement_limit,
        )
        check_count(owner, minimum=0, reset_holdoff=self.reset_holdoff)
        if not 0 < self.forgetting_factor <= 1:
            raise ValueError(
                f"{owner}.forgetting_factor must be in (0, 1], got {self.forgetting_factor}"
            )
        low, high = (list(self.parameter_range) + [math.nan, math.nan])[:2]
        if len(self.parameter_range) != 2 or not 0 < low <= 1 <= high < math.inf:
            raise ValueError(
                f"{owner}.parameter_range must be [low, high] with 0 < low <= 1 <= high, got "
                f"{self.parameter_range}"
            )


class OnlineParameterIdentifier(LeafSystem):
    """Recursive least squares on a model's base parameters (see the module).

    Args:
        regressor: The model's ``LinearInParameters`` (e.g. ``CartPoleRegressor``).
        nominal: The nominal physical parameters (the prior's mean, the range's reference).
        num_states: ``n``.
        num_controls: ``m``.
        period: The control period ``h`` (s).
        control_limit: The actuator's saturation (each control's magnitude).
        config: The estimator's settings.
        angle_indices: State entries whose differences are wrapped to ``(-pi, pi]``.
    """

    def __init__(
        self,
        regressor: LinearInParameters,
        nominal: np.ndarray,
        num_states: int,
        num_controls: int,
        period: float,
        control_limit: float,
        config: IdentificationConfig | None = None,
        angle_indices: tuple[int, ...] = (),
    ) -> None:
        super().__init__()
        if not isinstance(regressor, LinearInParameters):
            raise TypeError(
                "OnlineParameterIdentifier.regressor must be LinearInParameters, got "
                f"{type(regressor).__name__}"
            )
        check_positive("OnlineParameterIdentifier", period=period, control_limit=control_limit)
        self.config = IdentificationConfig() if config is None else config
        self.config.validate()
        self.regressor, self.period = regressor, float(period)
        self.control_limit = float(control_limit)
        self._nominal = np.asarray(nominal, dtype=float)
        if self._nominal.shape != (len(regressor.parameter_names),):
            raise ValueError(
                f"OnlineParameterIdentifier.nominal must have shape "
                f"({len(regressor.parameter_names)},), got {self._nominal.shape}"
            )
        self._angles = list(angle_indices)
        base = regressor.base_parameters(self._nominal)
        self._prior = np.diag((self.config.prior_relative_std * np.abs(base)) ** 2)
        self._declare(base, num_states, num_controls)
        self.update_ms: list[float] = []  # wall time of each update (diagnostics, not state)

    def _declare(self, base: np.ndarray, n: int, m: int) -> None:
        self._num_states = n
        self._state_port = self.DeclareVectorInputPort("state", n)
        self._control_port = self.DeclareVectorInputPort("control", m)
        self._estimate_index = self.DeclareDiscreteState(base)
        self._covariance_index = self.DeclareDiscreteState(self._prior.reshape(-1))
        # [previous state (n), has one, ticks since the last forget]
        self._previous_index = self.DeclareDiscreteState(np.zeros(n + 2))
        physical_covariance = self._physical_covariance(base, self._prior)
        self._parameters_index = self.DeclareDiscreteState(self._nominal.copy())
        self._physical_covariance_index = self.DeclareDiscreteState(physical_covariance)
        self._status_index = self.DeclareDiscreteState(np.zeros(len(STATUS_NAMES)))
        self.DeclareStateOutputPort("model_parameters", self._parameters_index)
        self.DeclareStateOutputPort("parameter_covariance", self._physical_covariance_index)
        self.DeclareStateOutputPort("status", self._status_index)
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, 0.0, self._update)

    # -- ports --------------------------------------------------------------------------------

    def get_state_input_port(self):
        """The measured state."""
        return self._state_port

    def get_control_input_port(self):
        """The control the plant received over the last period."""
        return self._control_port

    def get_model_parameters_output_port(self):
        """The physical estimate (clipped to its range), for the expert's model."""
        return self.GetOutputPort("model_parameters")

    def get_parameter_covariance_output_port(self):
        """The physical estimate's covariance, row-major."""
        return self.GetOutputPort("parameter_covariance")

    def get_status_output_port(self):
        """``STATUS_NAMES``."""
        return self.GetOutputPort("status")

    # -- reading a context --------------------------------------------------------------------

    def estimate(self, context) -> np.ndarray:
        """The physical estimate in ``context``."""
        return context.get_discrete_state(self._parameters_index).value().copy()

    def status(self, context) -> dict[str, float]:
        """``STATUS_NAMES`` -> value in ``context``."""
        values = context.get_discrete_state(self._status_index).value()
        return dict(zip(STATUS_NAMES, values.tolist(), strict=True))

    # -- the update ---------------------------------------------------------------------------

    def reset_statistics(self) -> None:
        """Forgets the recorded update times."""
        self.update_ms = []

    def _update(self, context, discrete_state) -> EventStatus:
        start = time.perf_counter()
        status = self._tick(context, discrete_state)
        self.update_ms.append((time.perf_counter() - start) * 1e3)
        return status

    def _tick(self, context, discrete_state) -> EventStatus:
        n = self._num_states
        state = np.asarray(self._state_port.Eval(context), dtype=float)
        control = np.asarray(self._control_port.Eval(context), dtype=float)
        previous = discrete_state.get_mutable_vector(self._previous_index).get_mutable_value()
        status = discrete_state.get_mutable_vector(self._status_index).get_mutable_value()
        good = bool(
            np.all(np.isfinite(control))
            and np.all(np.abs(state) <= self.config.measurement_limit)  # False for nan
        )
        status[0] = 0.0 if good else 1.0
        if good and previous[n] > 0.5:
            self._learn(discrete_state, previous, state, control, status)
        previous[n] = 1.0 if good else 0.0
        if good:
            previous[:n] = state
        return EventStatus.Succeeded()

    def _learn(self, discrete_state, previous, state, control, status) -> None:
        n, cfg = self._num_states, self.config
        difference = state - previous[:n]
        difference[self._angles] = wrap_angle(difference[self._angles])
        applied = np.clip(control, -self.control_limit, self.control_limit)
        rows, targets = self.regressor.regressor(previous[:n], difference / self.period, applied)
        estimate = discrete_state.get_mutable_vector(self._estimate_index).get_mutable_value()
        covariance_vector = discrete_state.get_mutable_vector(self._covariance_index)
        covariance = (
            covariance_vector.get_value().reshape(estimate.size, -1) / cfg.forgetting_factor
        )
        if np.trace(covariance) > np.trace(self._prior):
            covariance = self._prior.copy()
        innovation = targets - rows @ estimate
        noise = cfg.noise_std**2 * np.eye(len(targets))
        surprise = float(
            innovation @ np.linalg.solve(rows @ covariance @ rows.T + noise, innovation)
        )
        status[2] = surprise if math.isfinite(surprise) else math.inf
        since = previous[n + 1]
        if not surprise <= cfg.surprise_threshold and since >= cfg.reset_holdoff:
            covariance, since = self._prior.copy(), 0.0  # forget; do not learn the straddle
            status[3] += 1.0
        else:
            gain = np.linalg.solve(rows @ covariance @ rows.T + noise, rows @ covariance).T
            estimate += gain @ innovation
            covariance = covariance - gain @ rows @ covariance
            covariance = 0.5 * (covariance + covariance.T)
        previous[n + 1] = since + 1.0
        covariance_vector.SetFromVector(covariance.reshape(-1))
        self._publish(discrete_state, estimate, covariance, status)

    def _publish(self, discrete_state, estimate, covariance, status) -> None:
        parameters = discrete_state.get_mutable_vector(self._parameters_index).get_mutable_value()
        with np.errstate(all="ignore"):
            physical = self.regressor.physical_parameters(estimate)
        low, high = self.config.parameter_range
        bounded = np.where(np.isfinite(physical), physical, parameters)
        bounded = np.clip(bounded, low * self._nominal, high * self._nominal)
        status[1] = float(not np.array_equal(bounded, physical))
        parameters[:] = bounded
        discrete_state.get_mutable_vector(self._physical_covariance_index).SetFromVector(
            self._physical_covariance(estimate, covariance)
        )

    def _physical_covariance(self, base: np.ndarray, covariance: np.ndarray) -> np.ndarray:
        """``J P J'`` (row-major), ``J`` by central differences of ``physical_parameters``;
        non-finite entries (an estimate outside physics) are reported as ``inf``."""
        steps = 1e-6 * np.maximum(np.abs(base), 1e-9)
        jacobian = np.empty((len(self._nominal), base.size))
        with np.errstate(all="ignore"):
            for column, step in enumerate(steps):
                offset = np.zeros_like(base)
                offset[column] = step
                upper = self.regressor.physical_parameters(base + offset)
                lower = self.regressor.physical_parameters(base - offset)
                jacobian[:, column] = (upper - lower) / (2.0 * step)
            physical = jacobian @ covariance @ jacobian.T
        return np.where(np.isfinite(physical), physical, math.inf).reshape(-1)


__all__ = ["STATUS_NAMES", "IdentificationConfig", "OnlineParameterIdentifier"]
