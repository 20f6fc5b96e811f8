"""Differential dynamic programming (iLQR form) with Drake autodiff Jacobians.

This is Algorithm 1 of the paper (a backward pass computing feedback gains ``K`` and
feed-forward terms ``k`` from a quadratic expansion of the Bellman equation, then a forward pass
rolling the nonlinear dynamics out under the new controls), plus what a working solver needs and
the paper leaves out:

* **Discretisation**: the paper's explicit Euler at the control period,
  ``x[t+1] = x[t] + dt * f(x[t], u[t])`` (``EulerDiscretization``).
* **Derivatives**: ``A = dx[t+1]/dx[t]`` and ``B = dx[t+1]/du[t]`` come from Drake's
  ``AutoDiffXd``: the whole horizon is seeded with ``InitializeAutoDiff`` in one call, the
  continuous dynamics are evaluated once on the seeded ``(n + m, N)`` array, and
  ``ExtractGradient`` reads all ``N`` Jacobians back. No finite differences, no hand-derived
  formulas. ``SystemEulerDiscretization`` does the same through any scalar-convertible Drake
  ``System`` (slower: one ``EvalTimeDerivatives`` per knot).
* **Regularisation**: Levenberg-Marquardt on ``Q_uu`` (``Q_uu + mu I``); ``mu`` grows when the
  backward pass meets a non-positive-definite ``Q_uu`` or the line search fails, and shrinks after
  an accepted step (Tassa, Erez & Todorov 2012 schedule).
* **Control bounds**: a box-constrained QP per knot (Tassa, Mansard & Todorov 2014,
  "Control-limited DDP"): the feed-forward term solves ``min_k 0.5 k'Quu k + k'Qu`` subject to
  ``lower <= u + k <= upper`` and the feedback rows of clamped controls are zeroed. For ``m = 1``
  the QP has a closed form; for ``m > 1`` a projected-Newton iteration solves it. The forward pass
  also clamps, so no rolled-out control ever leaves the box.
* **Line search**: backtracking on the feed-forward term over a fixed list of step sizes,
  largest first; a step is accepted when the actual cost reduction is at least ``armijo`` times
  the reduction the quadratic model predicts.
* **Convergence**: the relative cost decrease of an accepted step, or the model's predicted
  decrease, falls below ``tolerance``.
* **Angle-aware cost**: ``AngleAwareQuadraticCost`` maps each angle ``q`` to the features
  ``(sin q, 1 - cos q)``, so the cost is smooth and periodic through ``+-pi`` (the hanging start)
  and its Gauss-Newton Hessian is positive semi-definite.

Array conventions: a horizon of ``N`` has ``N`` controls ``u[0..N-1]`` (shape ``(N, m)``) and
``N + 1`` states ``x[0..N]`` (shape ``(N + 1, n)``). The total cost is
``sum_t dt * l(x[t], u[t]) + phi(x[N])``.
"""

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np
from pydrake.autodiffutils import ExtractGradient, InitializeAutoDiff

from systems.control import ddp_compiled

ContinuousDynamics = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``f(x, u) -> xdot`` for ``x`` of shape ``(n, ...)`` and ``u`` of shape ``(m, ...)``, written
generically over the scalar type (float and ``AutoDiffXd`` object arrays)."""


class DiscreteDynamics(Protocol):
    """What the solver needs of a discretised model."""

    num_states: int
    num_controls: int
    time_step: float

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``x[t+1]`` for ``x`` of shape ``(n, ...)`` and ``u`` of shape ``(m, ...)``."""
        ...

    def jacobians(self, states: np.ndarray, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``A`` of shape ``(N, n, n)`` and ``B`` of shape ``(N, n, m)`` along a trajectory."""
        ...


class EulerDiscretization:
    """Explicit Euler ``x + dt f(x, u)`` of a vectorised continuous model, with autodiff Jacobians.

    Args:
        dynamics: The continuous model ``f(x, u)``; it must accept ``(n, ...)`` / ``(m, ...)``
            arrays of floats or of ``AutoDiffXd`` (e.g.
            ``systems.plants.cartpole.cartpole_dynamics`` with the parameters bound).
        num_states: ``n``.
        num_controls: ``m``.
        time_step: ``dt`` in seconds.
        float_dynamics: Optional: the same model for one state on Python floats,
            ``(x: list[n], u: list[m]) -> n floats`` (e.g. ``cartpole_dynamics_floats``). With
            it the solver's rollouts run on floats (``step_floats``), several times cheaper than
            numpy's per-call overhead on 4-element arrays; without it they use ``step``. The
            Jacobians always come from ``dynamics`` through autodiff.
        compiled_dynamics: Optional: the same model as a ``numba.njit`` function
            ``(x, u, parameters, out) -> None`` writing ``xdot`` into ``out`` (e.g.
            ``cartpole_dynamics_compiled``). With it (and ``DdpOptions.compiled``) the solver's
            rollouts and its ``m = 1`` backward pass run compiled
            (``systems.control.ddp_compiled``).
        parameters: The float array passed to ``compiled_dynamics`` (read at every call, so
            changing it in place changes the model).
    """

    def __init__(
        self,
        dynamics: ContinuousDynamics,
        num_states: int,
        num_controls: int,
        time_step: float,
        float_dynamics: Callable[[list[float], list[float]], Sequence[float]] | None = None,
        compiled_dynamics: Callable[..., None] | None = None,
        parameters: np.ndarray | None = None,
    ) -> None:
        if not (time_step > 0 and math.isfinite(time_step)):
            raise ValueError(f"time_step must be finite and > 0, got {time_step}")
        self.dynamics = dynamics
        self.float_dynamics = float_dynamics
        if compiled_dynamics is not None and parameters is None:
            raise ValueError("EulerDiscretization.compiled_dynamics needs its parameters array")
        self.compiled_dynamics = compiled_dynamics
        self.parameters = None if parameters is None else np.asarray(parameters, dtype=float)
        if self.parameters is not None and self.parameters is not parameters:
            raise ValueError(
                "EulerDiscretization.parameters must be a float64 numpy array (it is shared, "
                f"not copied), got {type(parameters).__name__}"
            )
        self.num_states = num_states
        self.num_controls = num_controls
        self.time_step = float(time_step)
        self._seed_cache: dict[int, np.ndarray] = {}

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One Euler step; vectorised over trailing axes."""
        return x + self.time_step * self.dynamics(x, u)

    def step_floats(self, x: list[float], u: list[float]) -> list[float]:
        """One Euler step of one state on Python floats (needs ``float_dynamics``).

        The same IEEE operations as ``step``, so the result is bit-identical to it.
        """
        dt = self.time_step
        return [xi + dt * di for xi, di in zip(x, self.float_dynamics(x, u), strict=True)]

    def jacobians(self, states: np.ndarray, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Autodiff ``A = I + dt df/dx``, ``B = dt df/du`` at each of the ``N`` knots.

        Args:
            states: Shape ``(N, n)`` (the last state of a trajectory is not needed).
            controls: Shape ``(N, m)``.
        """
        n, m = self.num_states, self.num_controls
        count = states.shape[0]
        values = np.concatenate([states.T, controls.T], axis=0)  # (n + m, N)
        seed = self._seed_cache.get(count)
        if seed is None:
            # Row i * N + k of the flattened values is variable i of knot k: derivative index i.
            seed = np.repeat(np.eye(n + m), count, axis=0)
            self._seed_cache[count] = seed
        z = InitializeAutoDiff(values.reshape(-1, 1), seed).reshape(n + m, count)
        xdot = np.asarray(self.dynamics(z[:n], z[n:]))
        gradient = ExtractGradient(xdot.reshape(-1, 1)).reshape(n, count, n + m)
        gradient = np.transpose(gradient, (1, 0, 2)) * self.time_step  # (N, n, n + m)
        a = gradient[:, :, :n] + np.eye(n)
        b = gradient[:, :, n:]
        return a, b


class SystemEulerDiscretization:
    """Explicit Euler of any continuous Drake ``System`` with ports (input 0, output-free state).

    Jacobians come from the system's ``ToAutoDiffXd()`` conversion: one context, one
    ``EvalTimeDerivatives`` and one ``ExtractGradient`` per knot. Slower than
    ``EulerDiscretization`` (no batching) but needs nothing but a scalar-convertible system.

    Args:
        system: A ``LeafSystem_[float]`` with continuous state ``n`` and vector input port 0 of
            size ``m``.
        context: Its context; the numeric parameters are read from it (and copied into the
            autodiff context) at construction.
        time_step: ``dt`` in seconds.
    """

    def __init__(self, system, context, time_step: float) -> None:
        self._system = system
        self._context = context.Clone()
        self._input = system.get_input_port(0)
        self._ad_system = system.ToAutoDiffXd()
        self._ad_context = self._ad_system.CreateDefaultContext()
        self._ad_context.SetTimeStateAndParametersFrom(context)
        self._ad_input = self._ad_system.get_input_port(0)
        self.num_states = context.num_continuous_states()
        self.num_controls = self._input.size()
        self.time_step = float(time_step)

    def _xdot(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        self._context.SetContinuousState(x)
        self._input.FixValue(self._context, u)
        return self._system.EvalTimeDerivatives(self._context).CopyToVector()

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One Euler step; vectorised over trailing axes by looping."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if x.ndim == 1:
            return x + self.time_step * self._xdot(x, u)
        flat_x = x.reshape(self.num_states, -1)
        flat_u = np.broadcast_to(u, (self.num_controls,) + x.shape[1:]).reshape(
            self.num_controls, -1
        )
        out = np.stack(
            [self._xdot(flat_x[:, j], flat_u[:, j]) for j in range(flat_x.shape[1])], axis=1
        )
        return x + self.time_step * out.reshape(x.shape)

    def jacobians(self, states: np.ndarray, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Autodiff ``A``, ``B`` per knot through the system's AutoDiffXd conversion."""
        n, m = self.num_states, self.num_controls
        a = np.empty((states.shape[0], n, n))
        b = np.empty((states.shape[0], n, m))
        for k, (x, u) in enumerate(zip(states, controls, strict=True)):
            z = InitializeAutoDiff(np.concatenate([x, u]))
            self._ad_context.SetContinuousState(z[:n, 0])
            self._ad_input.FixValue(self._ad_context, z[n:, 0])
            derivative = self._ad_system.EvalTimeDerivatives(self._ad_context).CopyToVector()
            gradient = ExtractGradient(derivative) * self.time_step
            a[k] = np.eye(n) + gradient[:, :n]
            b[k] = gradient[:, n:]
        return a, b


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
    """

    def __init__(
        self,
        state_weights: Sequence[float],
        control_weights: Sequence[float],
        terminal_weights: Sequence[float],
        angle_indices: Sequence[int] = (),
        target_state: Sequence[float] | None = None,
        target_control: Sequence[float] | None = None,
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
        error = states - self.target_state
        sin_e, cos_e = np.sin(error), np.cos(error)
        value_terms = np.where(self._is_angle, 1.0 - cos_e, 0.5 * error * error)
        gradient = np.where(self._is_angle, sin_e, error) * weights
        # Gauss-Newton: features (sin e, 1 - cos e) have Jacobian (cos e, sin e); J'J = 1.
        hessian_diag = np.broadcast_to(weights, states.shape)
        return value_terms @ weights, gradient, hessian_diag

    def running(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """``l`` per knot for ``states`` ``(..., n)`` and ``controls`` ``(..., m)``."""
        value, _, _ = self._state_terms(states, self.state_weights)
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


@dataclasses.dataclass
class DdpOptions:
    """Solver settings. Defaults suit the cart-pole at 50 Hz.

    Attributes:
        max_iterations: Upper bound on DDP iterations per ``solve`` call.
        tolerance: Stop when an accepted step lowers the cost by less than this fraction of it,
            or the quadratic model predicts less.
        regularization_initial: Starting Levenberg-Marquardt ``mu`` on ``Q_uu``.
        regularization_min: ``mu`` never shrinks below this (it is set to 0 under it).
        regularization_max: A solve gives up (returns what it has) above this ``mu``.
        regularization_factor: Base of the multiplicative ``mu`` schedule.
        line_search_steps: Step sizes tried on the feed-forward term, largest first.
        armijo: Accept a step whose actual decrease is at least this share of the predicted one.
        boxqp_iterations: Projected-Newton iterations for the ``m > 1`` box QP.
        compiled: Run the rollouts and the ``m = 1`` backward recursion as numba-compiled
            loops (``systems.control.ddp_compiled``) when the model offers compiled dynamics;
            False runs the interpreted reference loops (the same operations, several times slower).
    """

    max_iterations: int = 100  # offline solves converge in tens; MPC passes its own 1-2
    tolerance: float = 1e-6  # relative cost change: well below what changes the first control
    regularization_initial: float = 1e-6  # small: Gauss-Newton Q_uu is usually PD already
    regularization_min: float = 1e-8  # below this mu is numerically irrelevant
    regularization_max: float = 1e10  # beyond this the step is vanishingly small
    regularization_factor: float = 1.6  # Tassa 2012's delta_0
    line_search_steps: list[float] = dataclasses.field(
        default_factory=lambda: [1.0, 0.5, 0.25, 0.1, 0.03, 0.01]
    )  # halving first, then coarse: few rollouts before giving up
    armijo: float = 1e-4  # classic sufficient-decrease constant
    boxqp_iterations: int = 50  # projected Newton converges in a handful for small m
    compiled: bool = True  # the expert's loops compiled: about half of its time per tick

    def validate(self) -> None:
        """Raises ValueError naming the offending field."""
        if self.max_iterations < 1:
            raise ValueError(f"DdpOptions.max_iterations must be >= 1, got {self.max_iterations}")
        if not self.tolerance > 0:
            raise ValueError(f"DdpOptions.tolerance must be > 0, got {self.tolerance}")
        if not self.regularization_factor > 1:
            raise ValueError("DdpOptions.regularization_factor must be > 1")
        if not self.line_search_steps or any(not 0 < a <= 1 for a in self.line_search_steps):
            raise ValueError("DdpOptions.line_search_steps must be values in (0, 1]")


@dataclasses.dataclass
class DdpResult:
    """What ``DdpSolver.solve`` returns.

    Attributes:
        controls: Optimised controls, ``(N, m)``.
        states: Their Euler rollout from ``x0``, ``(N + 1, n)``.
        feedback_gains: ``K``, ``(N, m, n)``: ``u = controls + K (x - states)`` near the plan.
        feedforward: ``k`` of the last backward pass, ``(N, m)``.
        cost: Cost of ``controls``.
        cost_history: Cost of the initial rollout and after every iteration.
        iterations: Iterations run.
        converged: Whether the convergence test fired.
        regularization: Final ``mu``.
    """

    controls: np.ndarray
    states: np.ndarray
    feedback_gains: np.ndarray
    feedforward: np.ndarray
    cost: float
    cost_history: list[float]
    iterations: int
    converged: bool
    regularization: float


def _box_qp(
    hessian: np.ndarray,
    gradient: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    initial: np.ndarray,
    iterations: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Solves ``min 0.5 k'Hk + g'k`` s.t. ``lower <= k <= upper`` by projected Newton.

    Returns the minimiser and a boolean mask of the free (unclamped) coordinates.
    """
    k = np.clip(initial, lower, upper)
    free = np.ones_like(k, dtype=bool)
    for _ in range(iterations):
        grad = gradient + hessian @ k
        clamped = ((k <= lower) & (grad > 0)) | ((k >= upper) & (grad < 0))
        free = ~clamped
        if not free.any():
            break
        step = np.zeros_like(k)
        step[free] = -np.linalg.solve(hessian[np.ix_(free, free)], grad[free])
        # Armijo-projected line search on the QP.
        value = 0.5 * k @ hessian @ k + gradient @ k
        alpha = 1.0
        while alpha > 1e-10:
            candidate = np.clip(k + alpha * step, lower, upper)
            if (
                0.5 * candidate @ hessian @ candidate + gradient @ candidate
                <= value - 1e-12 * alpha
            ):
                break
            alpha *= 0.5
        else:
            break
        if np.max(np.abs(candidate - k)) < 1e-12:
            k = candidate
            break
        k = candidate
    return k, free


class DdpSolver:
    """Control-limited DDP on a discretised model and an ``AngleAwareQuadraticCost``-like cost.

    Args:
        dynamics: The discretised model (``EulerDiscretization`` or anything with its methods).
        cost: Running/terminal cost with ``running``, ``terminal``, ``running_derivatives``,
            ``terminal_derivatives`` (see ``AngleAwareQuadraticCost``).
        control_lower: Lower control bound, shape ``(m,)`` (``-inf`` for none).
        control_upper: Upper control bound, shape ``(m,)``.
        options: Solver settings.
    """

    def __init__(
        self,
        dynamics: DiscreteDynamics,
        cost: AngleAwareQuadraticCost,
        control_lower: Sequence[float],
        control_upper: Sequence[float],
        options: DdpOptions | None = None,
    ) -> None:
        self.dynamics = dynamics
        self.cost = cost
        self.options = DdpOptions() if options is None else options
        self.options.validate()
        self.control_lower = np.asarray(control_lower, dtype=float).reshape(-1)
        self.control_upper = np.asarray(control_upper, dtype=float).reshape(-1)
        m = dynamics.num_controls
        if self.control_lower.shape != (m,) or self.control_upper.shape != (m,):
            raise ValueError(f"control bounds must have shape ({m},)")
        if np.any(self.control_lower >= self.control_upper):
            raise ValueError("control_lower must be < control_upper elementwise")
        if cost.num_states != dynamics.num_states or cost.num_controls != m:
            raise ValueError("cost and dynamics disagree on the state or control dimension")
        self._alphas = np.asarray(self.options.line_search_steps, dtype=float)

    # -- rollouts ---------------------------------------------------------------------------

    def _compiled_model(self):
        """``(dynamics, parameters)`` for the compiled kernels, or None to interpret."""
        compiled = getattr(self.dynamics, "compiled_dynamics", None)
        if compiled is None or not self.options.compiled:
            return None
        return compiled, self.dynamics.parameters

    def _float_steps(self) -> Callable[[list[float], list[float]], list[float]] | None:
        if getattr(self.dynamics, "float_dynamics", None) is None:
            return None
        return self.dynamics.step_floats

    def rollout(self, x0: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """Euler rollout of ``controls`` ``(N, m)`` from ``x0``; returns ``(N + 1, n)``.

        A rollout that diverges (an infinite angle) is nan from there on.
        """
        horizon = controls.shape[0]
        model = self._compiled_model()
        if model is not None:
            return ddp_compiled.rollout(
                *model,
                self.dynamics.time_step,
                np.ascontiguousarray(x0, dtype=float),
                np.ascontiguousarray(controls, dtype=float),
            )
        step_floats = self._float_steps()
        if step_floats is not None:
            x = x0.tolist()
            rows = [x]
            try:
                for u in controls.tolist():
                    x = step_floats(x, u)
                    rows.append(x)
            except (ValueError, OverflowError):
                rows.extend([[math.nan] * x0.size] * (horizon + 1 - len(rows)))
            return np.array(rows)
        states = np.empty((horizon + 1, x0.size))
        states[0] = x0
        for t in range(horizon):
            states[t + 1] = self.dynamics.step(states[t], controls[t])
        return states

    def _forward(self, x0, states, controls, feedforward, gains, alpha):
        """Rolls out ``u = controls + alpha k + K (x - states)``, clamped into the bounds.

        Returns the new states ``(N + 1, n)``, controls ``(N, m)`` and cost (``inf`` if the
        rollout diverged).
        """
        model = self._compiled_model()
        if model is not None:
            new_states, new_controls, finite = ddp_compiled.forward_pass(
                *model,
                self.dynamics.time_step,
                x0,
                states,
                controls,
                feedforward,
                gains,
                float(alpha),
                self.control_lower,
                self.control_upper,
            )
            if not finite:
                return states, controls, math.inf
            with np.errstate(invalid="ignore", over="ignore"):
                cost = float(self.cost.total(new_states, new_controls, self.dynamics.time_step))
            return new_states, new_controls, cost
        step_floats = self._float_steps()
        if step_floats is not None:
            return self._forward_floats(
                step_floats, x0, states, controls, feedforward, gains, alpha
            )
        horizon = controls.shape[0]
        new_states = np.empty_like(states)
        new_controls = np.empty_like(controls)
        new_states[0] = x0
        lower, upper = self.control_lower, self.control_upper
        step = self.dynamics.step
        shifted = controls + alpha * feedforward
        x = x0
        # A too-long step can diverge to inf/nan; the line search rejects it by its cost.
        with np.errstate(invalid="ignore", over="ignore"):
            for t in range(horizon):
                u = shifted[t] + gains[t] @ (x - states[t])
                u = np.minimum(np.maximum(u, lower), upper)
                new_controls[t] = u
                x = step(x, u)
                new_states[t + 1] = x
            cost = float(self.cost.total(new_states, new_controls, self.dynamics.time_step))
        return new_states, new_controls, cost

    def _forward_floats(self, step_floats, x0, states, controls, feedforward, gains, alpha):
        """``_forward`` on Python floats (``step_floats``): the same loop without numpy's
        per-call overhead on 4-element arrays."""
        nominal = states.tolist()
        shifted = (controls + alpha * feedforward).tolist()
        gain_rows = gains.tolist()
        lower, upper = self.control_lower.tolist(), self.control_upper.tolist()
        x = x0.tolist()
        new_states = [x]
        new_controls = []
        try:
            # zip stops at the N controls (``nominal`` holds N + 1 states).
            for u_nominal, gain, x_nominal in zip(shifted, gain_rows, nominal, strict=False):
                u = []
                for u_j, row, lo, hi in zip(u_nominal, gain, lower, upper, strict=True):
                    for g, a, b in zip(row, x, x_nominal, strict=True):
                        u_j += g * (a - b)
                    u.append(min(max(u_j, lo), hi))
                new_controls.append(u)
                x = step_floats(x, u)
                new_states.append(x)
        except (ValueError, OverflowError):
            # Diverged (e.g. math.sin of an infinite angle): the line search rejects the step.
            return states, controls, math.inf
        new_states = np.array(new_states)
        new_controls = np.array(new_controls)
        with np.errstate(invalid="ignore", over="ignore"):
            cost = float(self.cost.total(new_states, new_controls, self.dynamics.time_step))
        return new_states, new_controls, cost

    # -- backward pass ----------------------------------------------------------------------

    def _backward(self, states, controls, mu):
        """One backward pass. Returns ``(k, K, dv_linear, dv_quadratic)`` or None if not PD."""
        dt = self.dynamics.time_step
        horizon = controls.shape[0]
        n, m = states.shape[1], controls.shape[1]
        a, b = self.dynamics.jacobians(states[:-1], controls)
        lx, lu, lxx, luu = self.cost.running_derivatives(states[:-1], controls)
        vx, vxx = self.cost.terminal_derivatives(states[-1])
        # Stack [A B] so the Q expansion is two products per knot.
        f = np.concatenate([a, b], axis=2)  # (N, n, n + m)
        lz = np.concatenate([lx, lu], axis=1) * dt
        lzz = np.zeros((horizon, n + m, n + m))
        lzz[:, :n, :n] = lxx * dt
        lzz[:, n:, n:] = luu * dt
        ft = np.transpose(f, (0, 2, 1))
        lower = self.control_lower - controls
        upper = self.control_upper - controls
        if m == 1 and self.options.compiled:
            feedforward, gains, dv1, dv2, positive = ddp_compiled.backward_scalar_control(
                f, lz, lzz, np.ascontiguousarray(vx), np.ascontiguousarray(vxx), lower, upper, mu
            )
            return (feedforward, gains, dv1, dv2) if positive else None
        recursion = self._backward_scalar_control if m == 1 else self._backward_general
        return recursion(f, ft, lz, lzz, vx, vxx, lower, upper, mu)

    def _backward_general(self, f, ft, lz, lzz, vx, vxx, lower, upper, mu):
        """``_backward``'s recursion for any number of controls (a box QP per knot).

        Args:
            f: ``[A B]`` per knot ``(N, n, n + m)``; ``ft`` its transpose.
            lz, lzz: Running cost gradient ``(N, n + m)`` and Hessian ``(N, n + m, n + m)``
                (times ``dt``).
            vx, vxx: Terminal value gradient and Hessian.
            lower, upper: Bounds on the control step ``(N, m)``.
            mu: Regularisation of ``Q_uu``.
        """
        horizon, n = f.shape[0], f.shape[1]
        m = f.shape[2] - n
        feedforward = np.empty((horizon, m))
        gains = np.empty((horizon, m, n))
        dv1 = 0.0
        dv2 = 0.0
        for t in range(horizon - 1, -1, -1):
            ft_t = ft[t]
            vf = vxx @ f[t]
            qz = lz[t] + ft_t @ vx
            qzz = lzz[t] + ft_t @ vf
            qx, qxx = qz[:n], qzz[:n, :n]
            qu, qux, quu = qz[n:], qzz[n:, :n], qzz[n:, n:]
            h = quu + mu * np.eye(m)
            try:
                np.linalg.cholesky(h)
            except np.linalg.LinAlgError:
                return None
            previous = feedforward[t + 1] if t + 1 < horizon else np.zeros(m)
            k, free = _box_qp(h, qu, lower[t], upper[t], previous, self.options.boxqp_iterations)
            big_k = np.zeros((m, n))
            if free.any():
                big_k[free] = -np.linalg.solve(h[np.ix_(free, free)], qux[free])
            feedforward[t] = k
            gains[t] = big_k
            dv1 += k @ qu
            dv2 += 0.5 * k @ quu @ k
            # Value update (Tassa 2012, eq. 11), with the unregularised Q_uu.
            kt_quu = big_k.T @ quu
            vx = qx + kt_quu @ k + big_k.T @ qu + qux.T @ k
            vxx = qxx + kt_quu @ big_k + big_k.T @ qux + qux.T @ big_k
            vxx = 0.5 * (vxx + vxx.T)
        return feedforward, gains, dv1, dv2

    @staticmethod
    def _backward_scalar_control(f, ft, lz, lzz, vx, vxx, lower, upper, mu):
        """``_backward``'s recursion for one control (``m = 1``), the MPC's case.

        The box QP has a closed form and the value update is rank one. Per knot this is three
        small matrix products and two rank-one updates; the scalars stay Python floats, so the
        loop makes about half the numpy calls of ``_backward_general`` (the same result to
        rounding; a test compares them), and this loop is most of the expert's time outside
        the Jacobians. Arguments as ``_backward_general``.
        """
        horizon, n = f.shape[0], f.shape[1]
        feedforward = np.empty((horizon, 1))
        gains = np.empty((horizon, 1, n))
        lower_bounds = lower[:, 0].tolist()
        upper_bounds = upper[:, 0].tolist()
        dv1 = 0.0
        dv2 = 0.0
        for t in range(horizon - 1, -1, -1):
            ft_t = ft[t]
            qz = lz[t] + ft_t @ vx
            qzz = lzz[t] + ft_t @ (vxx @ f[t])
            quu0 = float(qzz[n, n])
            h = quu0 + mu
            if not h > 0:
                return None
            qu0 = float(qz[n])
            qux0 = qzz[n, :n]
            k0 = -qu0 / h
            if lower_bounds[t] <= k0 <= upper_bounds[t]:
                gain = qux0 * (-1.0 / h)
                gains[t, 0] = gain
                vx = qz[:n] + gain * (quu0 * k0 + qu0) + qux0 * k0
                vxx = qzz[:n, :n] + np.multiply.outer(qux0, qux0) * (quu0 / (h * h) - 2.0 / h)
            else:
                k0 = lower_bounds[t] if k0 < lower_bounds[t] else upper_bounds[t]
                gains[t, 0] = 0.0
                vx = qz[:n] + qux0 * k0
                vxx = qzz[:n, :n]
            feedforward[t, 0] = k0
            dv1 += k0 * qu0
            dv2 += 0.5 * k0 * k0 * quu0
        return feedforward, gains, dv1, dv2

    # -- main loop --------------------------------------------------------------------------

    def solve(
        self,
        x0: Sequence[float],
        initial_controls: np.ndarray,
        max_iterations: int | None = None,
        regularization: float | None = None,
    ) -> DdpResult:
        """Optimises a control sequence from ``x0``.

        Args:
            x0: Initial state ``(n,)``.
            initial_controls: Initial guess ``(N, m)``, clamped into the bounds. From the hanging
                state an all-zero guess is a stationary point: pass something nonzero.
            max_iterations: Overrides ``options.max_iterations`` (MPC passes 1 or 2).
            regularization: Starting ``mu`` (MPC passes the last tick's); default from options.

        Returns:
            The optimised plan with its gains and cost history.
        """
        opts = self.options
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        n, m = self.dynamics.num_states, self.dynamics.num_controls
        controls = np.asarray(initial_controls, dtype=float)
        if controls.ndim == 1 and m == 1:
            controls = controls[:, None]
        if x0.shape != (n,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be {n} finite values, got {x0}")
        if controls.ndim != 2 or controls.shape[1] != m or controls.shape[0] < 1:
            raise ValueError(f"initial_controls must have shape (N, {m}), got {controls.shape}")
        if not np.all(np.isfinite(controls)):
            raise ValueError("initial_controls must be finite")
        controls = np.clip(controls, self.control_lower, self.control_upper)
        iterations = opts.max_iterations if max_iterations is None else int(max_iterations)
        mu = opts.regularization_initial if regularization is None else float(regularization)
        delta = 1.0
        states = self.rollout(x0, controls)
        cost = float(self.cost.total(states, controls, self.dynamics.time_step))
        history = [cost]
        feedforward = np.zeros_like(controls)
        gains = np.zeros((controls.shape[0], m, n))
        converged = False
        done = 0
        for _ in range(iterations):
            done += 1
            backward = None
            while backward is None:
                backward = self._backward(states, controls, mu)
                if backward is None:
                    delta = max(opts.regularization_factor, delta * opts.regularization_factor)
                    mu = max(opts.regularization_min, mu * delta)
                    if mu > opts.regularization_max:
                        break
            if backward is None:
                break
            feedforward, gains, dv1, dv2 = backward
            accepted = False
            for alpha in self._alphas:
                expected = -(alpha * dv1 + alpha * alpha * dv2)  # decrease the model predicts
                if alpha == self._alphas[0] and expected < opts.tolerance * max(abs(cost), 1e-12):
                    converged = True
                    break
                new_states, new_controls, new_cost = self._forward(
                    x0, states, controls, feedforward, gains, alpha
                )
                if math.isfinite(new_cost) and cost - new_cost >= opts.armijo * expected:
                    accepted = True
                    break
            if converged:
                history.append(cost)
                break
            if accepted:
                improvement = cost - new_cost
                states, controls, cost = new_states, new_controls, new_cost
                history.append(cost)
                delta = min(1.0 / opts.regularization_factor, delta / opts.regularization_factor)
                mu *= delta
                if mu < opts.regularization_min:
                    mu = 0.0
                if improvement < opts.tolerance * max(abs(cost), 1e-12):
                    converged = True
                    break
            else:
                history.append(cost)
                delta = max(opts.regularization_factor, delta * opts.regularization_factor)
                mu = max(opts.regularization_min, mu * delta)
                if mu > opts.regularization_max:
                    break
        return DdpResult(
            controls=controls,
            states=states,
            feedback_gains=gains,
            feedforward=feedforward,
            cost=cost,
            cost_history=history,
            iterations=done,
            converged=converged,
            regularization=mu,
        )
