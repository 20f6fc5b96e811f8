"""The rally car's learned model, learning on while the car drives: ``OnlineSsgpLearner``.

A Drake ``LeafSystem`` that takes a fitted ``systems.plants.ssgp_bicycle.SsgpBicycleModel`` and,
every control period, adds the sample the last period gave to each of its three GPs: the
inputs ``[vx, vy, yaw_rate, steering, throttle]`` at the previous tick and, as outputs, the
velocities' forward differences over the period. Each sample is one rank-1 update of ``A``'s
Cholesky factor and of ``Phi' y`` (``systems.learning.ssgp``, O(m^2)), so after ``n`` ticks the
posterior is exactly the batch posterior on the fit's data plus those ``n`` samples (a test
checks it to 1e-8); the hyperparameters stay those of the fit.

Ports: inputs ``state`` (6) and ``control`` (2, the command held over the last period, e.g.
the expert's own output); output ``model_parameters``, the model's packed vector
(``pack_layout``) for ``DdpMpcController.get_model_parameters_input_port()``. Everything the
learner knows lives in the context's discrete state (the three factors, ``Phi' y``, the last
state and the sample count), so contexts clone and simulations replay. A non-finite state or
control adds no sample (and the next tick's difference is skipped).
"""

import copy

import numpy as np
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from systems.learning.ssgp import cholesky_rank_one_update, posterior_weights
from systems.plants.ssgp_bicycle import SsgpBicycleModel, learning_inputs
from systems.validation import check_positive


class OnlineSsgpLearner(LeafSystem):
    """Rank-1 updates of a fitted SSGP bicycle model once per period (see the module).

    Args:
        model: The fitted model (copied; the copy's hyperparameters stay fixed).
        period: The sampling period (s): the expert's control period.
    """

    def __init__(self, model: SsgpBicycleModel, period: float) -> None:
        super().__init__()
        if not isinstance(model, SsgpBicycleModel):
            raise TypeError(
                f"OnlineSsgpLearner.model must be a SsgpBicycleModel, got {type(model).__name__}"
            )
        check_positive("OnlineSsgpLearner", period=period)
        self.model = copy.deepcopy(model)
        self.period = float(period)
        self._sizes = [process.num_features for process in self.model.processes]
        posterior = []
        for process in self.model.processes:
            lower, projected = process.posterior()
            posterior += [lower.reshape(-1), projected]
        self._state_port = self.DeclareVectorInputPort("state", 6)
        self._control_port = self.DeclareVectorInputPort("control", 2)
        self._posterior_index = self.DeclareDiscreteState(np.concatenate(posterior))
        # [has a previous tick, its state (6), samples added]
        self._previous_index = self.DeclareDiscreteState(np.zeros(8))
        packed = self.model.default_parameters()
        self.DeclareVectorOutputPort(
            "model_parameters",
            BasicVector(packed),
            self._calc_parameters,
            prerequisites_of_calc={self.xd_ticket()},
        )
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, 0.0, self._update)

    def get_state_input_port(self):
        """The car's state ``[x, y, yaw, vx, vy, yaw_rate]``."""
        return self._state_port

    def get_control_input_port(self):
        """The command ``[steering, throttle]`` applied over the last period."""
        return self._control_port

    def get_model_parameters_output_port(self):
        """The model's packed parameter vector after the samples so far."""
        return self.GetOutputPort("model_parameters")

    def samples_added(self, context) -> int:
        """Samples this context's learner has added to the fit's."""
        return int(context.get_discrete_state(self._previous_index).value()[7])

    def posterior(self, context) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per GP, ``(L, Phi' y)`` in ``context`` (copies)."""
        vector = context.get_discrete_state(self._posterior_index).value()
        return [(lower.copy(), projected.copy()) for lower, projected in self._split(vector)]

    def _split(self, vector: np.ndarray):
        start, parts = 0, []
        for size in self._sizes:
            lower = vector[start : start + size * size].reshape(size, size)
            start += size * size
            parts.append((lower, vector[start : start + size]))
            start += size
        return parts

    def _calc_parameters(self, context, output) -> None:
        vector = context.get_discrete_state(self._posterior_index).value()
        weights = [posterior_weights(lower, projected) for lower, projected in self._split(vector)]
        output.SetFromVector(self.model.packed_parameters(weights))

    def _update(self, context, discrete_state) -> EventStatus:
        state = self._state_port.Eval(context)
        control = self._control_port.Eval(context)
        previous = discrete_state.get_mutable_vector(self._previous_index).get_mutable_value()
        finite = bool(np.all(np.isfinite(state)) and np.all(np.isfinite(control)))
        if finite and previous[0] > 0.5:
            inputs = learning_inputs(previous[None, 1:7], control[None])[0]
            accelerations = (state[3:6] - previous[4:7]) / self.period
            posterior = discrete_state.get_mutable_vector(self._posterior_index)
            parts = self._split(posterior.get_mutable_value())
            for k, (process, (lower, projected)) in enumerate(
                zip(self.model.processes, parts, strict=True)
            ):
                phi = process.features(inputs)
                cholesky_rank_one_update(lower, phi)
                projected += phi * accelerations[k]
            previous[7] += 1.0
        previous[0] = 1.0 if finite else 0.0
        if finite:
            previous[1:7] = state
        return EventStatus.Succeeded()


__all__ = ["OnlineSsgpLearner"]
