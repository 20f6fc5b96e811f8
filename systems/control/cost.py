"""The DDP expert's cost: quadratic in features of the state error, with angles periodic."""

from collections.abc import Sequence

import numba
import numpy as np

from systems.scalars import drake_scalar_arithmetic


@numba.njit(cache=True)
def _compiled_state_terms(states, target, is_angle, weights, limits, limit_weight, limited):
    """The elementwise part of :meth:`AngleAwareQuadraticCost._state_terms` on ``(rows, n)``
    float64 states: ``(value_terms, gradient, hessian_diag, limit_value)``, each entry by the
    same operations in the same order as the numpy expressions (the weighted sum of
    ``value_terms`` stays numpy's, whose summation order is its own)."""
    rows, n = states.shape
    value_terms = np.empty((rows, n))
    gradient = np.empty((rows, n))
    hessian = np.empty((rows, n))
    limit_value = np.zeros(rows)
    excess = np.empty(n)
    for r in range(rows):
        for j in range(n):
            error = states[r, j] - target[j]
            if is_angle[j]:
                value_terms[r, j] = 1.0 - np.cos(error)
                gradient[r, j] = np.sin(error) * weights[j]
            else:
                value_terms[r, j] = 0.5 * error * error
                gradient[r, j] = error * weights[j]
            hessian[r, j] = weights[j]
        if not limited:
            continue
        squares = 0.0
        for j in range(n):
            beyond = np.abs(states[r, j]) - limits[j]
            excess[j] = beyond if beyond > 0.0 else 0.0
            squares += excess[j] * excess[j]
        limit_value[r] = 0.5 * limit_weight * squares
        for j in range(n):
            state = states[r, j]
            sign = 1.0 if state > 0.0 else (-1.0 if state < 0.0 else 0.0)
            gradient[r, j] = gradient[r, j] + limit_weight * excess[j] * sign
            hessian[r, j] = hessian[r, j] + limit_weight * (1.0 if excess[j] > 0.0 else 0.0)
    return value_terms, gradient, hessian, limit_value


class AngleAwareQuadraticCost:
    """Quadratic cost on features of the state error, with angles as ``(sin, 1 - cos)``.

    ``l(x, u) = 0.5 * phi(x)' W phi(x) + 0.5 * (u - u_ref)' R (u - u_ref)`` (running, per second)
    and ``phi_T(x) = 0.5 * phi(x)' W_T phi(x)`` (terminal), where ``phi`` holds ``x_i - x_ref_i``
    for ordinary coordinates and ``(sin e_i, 1 - cos e_i)`` with ``e_i = x_i - x_ref_i`` for the
    angle coordinates; each angle's weight applies to both of its features, so an angle's term is
    ``w_i (1 - cos e_i)``: zero at the target, largest half a turn away, smooth everywhere.

    The solver uses the Gauss-Newton Hessian ``J' W J`` (``J = dphi/dx``), which is positive
    semi-definite even where the exact Hessian of ``1 - cos`` is not (near the hanging state).

    Args:
        state_weights: ``W`` diagonal, one weight per state coordinate.
        control_weights: ``R`` diagonal, one weight per control.
        terminal_weights: ``W_T`` diagonal, one per state coordinate.
        angle_indices: Which state coordinates are angles.
        target_state: ``x_ref`` (default zeros).
        target_control: ``u_ref`` (default zeros).
        state_limits: Soft bounds on ``|x_i|`` (``inf``: none; default none): beyond one, the
            cost grows by ``0.5 * limit_weight * (|x_i| - limit_i)^2`` (running, per second, and
            terminal), e.g. to keep a cart away from the end of its rail.
        limit_weight: The soft bounds' weight.
    """

    def __init__(
        self,
        state_weights: Sequence[float],
        control_weights: Sequence[float],
        terminal_weights: Sequence[float],
        angle_indices: Sequence[int] = (),
        target_state: Sequence[float] | None = None,
        target_control: Sequence[float] | None = None,
        state_limits: Sequence[float] | None = None,
        limit_weight: float = 0.0,
    ) -> None:
        self.state_weights = np.asarray(state_weights, dtype=float)
        self.control_weights = np.asarray(control_weights, dtype=float)
        self.terminal_weights = np.asarray(terminal_weights, dtype=float)
        n, m = self.state_weights.size, self.control_weights.size
        for name, weights, size in (
            ("state_weights", self.state_weights, n),
            ("terminal_weights", self.terminal_weights, n),
            ("control_weights", self.control_weights, m),
        ):
            if weights.shape != (size,) or not np.all(np.isfinite(weights)) or np.any(weights < 0):
                raise ValueError(f"{name} must be {size} finite values >= 0, got {weights}")
        self.angle_indices = tuple(int(i) for i in angle_indices)
        if any(not 0 <= i < n for i in self.angle_indices):
            raise ValueError(f"angle_indices must lie in [0, {n}), got {self.angle_indices}")
        self.target_state = np.zeros(n) if target_state is None else np.asarray(target_state, float)
        self.target_control = (
            np.zeros(m) if target_control is None else np.asarray(target_control, float)
        )
        self._is_angle = np.zeros(n, dtype=bool)
        self._is_angle[list(self.angle_indices)] = True
        limits = np.full(n, np.inf) if state_limits is None else np.asarray(state_limits, float)
        if limits.shape != (n,) or np.any(np.isnan(limits)) or np.any(limits <= 0):
            raise ValueError(f"state_limits must be {n} values > 0 (inf: none), got {limits}")
        if not (np.isfinite(limit_weight) and limit_weight >= 0):
            raise ValueError(f"limit_weight must be finite and >= 0, got {limit_weight}")
        self.state_limits, self.limit_weight = limits, float(limit_weight)
        self._limited = bool(np.any(np.isfinite(limits)) and limit_weight > 0)

    @property
    def num_states(self) -> int:
        """``n``."""
        return self.state_weights.size

    @property
    def num_controls(self) -> int:
        """``m``."""
        return self.control_weights.size

    def _state_terms(self, states: np.ndarray, weights: np.ndarray):
        """Value, gradient and Gauss-Newton Hessian diagonal of the state part, per row."""
        if states.dtype == np.float64 and states.ndim >= 1:
            return self._compiled_terms(states, weights)
        with drake_scalar_arithmetic(states):
            return self._numpy_terms(states, weights)

    def _compiled_terms(self, states: np.ndarray, weights: np.ndarray):
        """:meth:`_numpy_terms` on float64 rows, compiled (the same values bit for bit)."""
        rows = np.ascontiguousarray(states.reshape(-1, states.shape[-1]))
        value_terms, gradient, hessian, limit_value = _compiled_state_terms(
            rows,
            self.target_state,
            self._is_angle,
            np.ascontiguousarray(weights, dtype=np.float64),
            self.state_limits,
            self.limit_weight,
            self._limited,
        )
        shape = states.shape
        value = value_terms.reshape(shape) @ weights  # numpy's product, as in _numpy_terms
        if self._limited:
            value = value + limit_value.reshape(shape[:-1])
        return value, gradient.reshape(shape), hessian.reshape(shape)

    def _numpy_terms(self, states: np.ndarray, weights: np.ndarray):
        """:meth:`_state_terms` in numpy, for any dtype (symbolic states among them)."""
        error = states - self.target_state
        sin_e, cos_e = np.sin(error), np.cos(error)
        value_terms = np.where(self._is_angle, 1.0 - cos_e, 0.5 * error * error)
        gradient = np.where(self._is_angle, sin_e, error) * weights
        # Gauss-Newton: features (sin e, 1 - cos e) have Jacobian (cos e, sin e); J'J = 1.
        hessian_diag = np.broadcast_to(weights, states.shape)
        value = value_terms @ weights
        if self._limited:
            if states.dtype == object:  # symbolic (the IPOPT check): the value only
                return value + self._symbolic_limit_value(states), gradient, hessian_diag
            excess = np.maximum(np.abs(states) - self.state_limits, 0.0)
            weight = self.limit_weight
            value = value + 0.5 * weight * np.sum(excess * excess, axis=-1)
            gradient = gradient + weight * excess * np.sign(states)
            hessian_diag = hessian_diag + weight * (excess > 0)
        return value, gradient, hessian_diag

    def _symbolic_limit_value(self, states: np.ndarray):
        """The soft bounds' term on ``pydrake.symbolic`` entries (Drake's ``max`` and ``abs``)."""
        from pydrake.math import abs as drake_abs
        from pydrake.math import max as drake_max

        def term(value, limit):
            excess = drake_max(drake_abs(value) - limit, 0.0)
            return 0.5 * self.limit_weight * excess * excess

        elementwise = np.frompyfunc(term, 2, 1)
        limited = np.flatnonzero(np.isfinite(self.state_limits))
        return elementwise(states[..., limited], self.state_limits[limited]).sum(axis=-1)

    def running(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """``l`` per knot for ``states`` ``(..., n)`` and ``controls`` ``(..., m)``."""
        value, _, _ = self._state_terms(states, self.state_weights)
        with drake_scalar_arithmetic(np.asarray(controls)):
            du = controls - self.target_control
            return value + 0.5 * (du * du) @ self.control_weights

    def terminal(self, state: np.ndarray) -> np.ndarray:
        """``phi_T`` for ``state`` ``(..., n)``."""
        value, _, _ = self._state_terms(state, self.terminal_weights)
        return value

    def running_derivatives(self, states: np.ndarray, controls: np.ndarray):
        """``l_x (N, n)``, ``l_u (N, m)``, ``l_xx (N, n, n)``, ``l_uu (N, m, m)`` (``l_ux = 0``)."""
        _, lx, hess = self._state_terms(states, self.state_weights)
        lu = (controls - self.target_control) * self.control_weights
        count = states.shape[0]
        lxx = np.zeros((count, self.num_states, self.num_states))
        idx = np.arange(self.num_states)
        lxx[:, idx, idx] = hess
        luu = np.broadcast_to(np.diag(self.control_weights), (count,) + (self.num_controls,) * 2)
        return lx, lu, lxx, luu

    def terminal_derivatives(self, state: np.ndarray):
        """``phi_x (n,)`` and Gauss-Newton ``phi_xx (n, n)``."""
        _, gradient, hess = self._state_terms(state, self.terminal_weights)
        return gradient, np.diag(hess)

    def total(self, states: np.ndarray, controls: np.ndarray, time_step: float) -> np.ndarray:
        """``sum_t dt l(x_t, u_t) + phi_T(x_N)``; ``states`` ``(N+1, ..., n)``."""
        return time_step * self.running(states[:-1], controls).sum(axis=0) + self.terminal(
            states[-1]
        )
