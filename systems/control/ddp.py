"""Differential dynamic programming (iLQR form) with Drake autodiff Jacobians.

This is Algorithm 1 of the paper (a backward pass computing feedback gains ``K`` and
feed-forward terms ``k`` from a quadratic expansion of the Bellman equation, then a forward pass
rolling the nonlinear dynamics out under the new controls), plus what a working solver needs and
the paper leaves out:

* **Discretisation**: the paper's explicit Euler at the control period,
  ``x[t+1] = x[t] + dt * f(x[t], u[t])`` (``systems.control.discretization``).
* **Derivatives**: ``A = dx[t+1]/dx[t]`` and ``B = dx[t+1]/du[t]`` come from Drake's
  ``AutoDiffXd``: the whole horizon is seeded with ``InitializeAutoDiff`` in one call, the
  continuous dynamics are evaluated once on the seeded ``(n + m, N)`` array, and
  ``ExtractGradient`` reads all ``N`` Jacobians back. No finite differences, no hand-derived
  formulas. ``SystemEulerDiscretization`` does the same through any scalar-convertible Drake
  ``System`` (slower: one ``EvalTimeDerivatives`` per knot). Where the model's dynamics are
  also written for Drake's symbolic scalar, ``systems.control.symbolic_jacobians`` derives the
  same Jacobians once by symbolic differentiation and compiles them (numba), and the solver
  runs that kernel instead (``DdpOptions.compiled``).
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
import time
from collections.abc import Callable, Sequence

import numpy as np

from systems.control import ddp_compiled
from systems.control.cost import AngleAwareQuadraticCost
from systems.control.discretization import DiscreteDynamics
from systems.validation import check_count, check_non_negative, check_positive, check_probability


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
            loops (``systems.control.ddp_compiled``) when the model offers compiled dynamics,
            and the Jacobians through its compiled kernel when it offers one
            (``EulerDiscretization.compiled_jacobians``); False runs the interpreted reference
            loops (the same operations, several times slower) and the autodiff Jacobians.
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
        owner = "DdpOptions"
        check_count(
            owner, max_iterations=self.max_iterations, boxqp_iterations=self.boxqp_iterations
        )
        check_positive(owner, tolerance=self.tolerance, regularization_min=self.regularization_min)
        check_positive(owner, regularization_max=self.regularization_max)
        check_non_negative(owner, regularization_initial=self.regularization_initial)
        if not self.regularization_min < self.regularization_max:
            raise ValueError(
                f"{owner}.regularization_min must be < regularization_max, got "
                f"{self.regularization_min} and {self.regularization_max}"
            )
        factor = self.regularization_factor
        if not (math.isfinite(factor) and factor > 1):
            raise ValueError(f"{owner}.regularization_factor must be finite and > 1, got {factor}")
        check_probability(owner, armijo=self.armijo)
        steps = self.line_search_steps
        if not steps or any(not 0 < a <= 1 for a in steps):
            raise ValueError(f"{owner}.line_search_steps must be values in (0, 1], got {steps}")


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
        deadline_hit: Whether the iterations stopped because the ``deadline`` passed.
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
    deadline_hit: bool = False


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

    def _jacobians(self, states, controls) -> tuple[np.ndarray, np.ndarray]:
        """``A``, ``B``: compiled when the model offers compiled Jacobians and
        ``options.compiled`` allows them, else from autodiff."""
        if getattr(self.dynamics, "compiled_jacobians", None) is None:
            return self.dynamics.jacobians(states, controls)
        return self.dynamics.jacobians(states, controls, compiled=self.options.compiled)

    def _backward(self, states, controls, mu):
        """One backward pass. Returns ``(k, K, dv_linear, dv_quadratic)`` or None if not PD."""
        dt = self.dynamics.time_step
        horizon = controls.shape[0]
        n, m = states.shape[1], controls.shape[1]
        a, b = self._jacobians(states[:-1], controls)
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
        if m > 1 and self.options.compiled:
            feedforward, gains, dv1, dv2, positive = ddp_compiled.backward_general(
                np.ascontiguousarray(f),
                np.ascontiguousarray(lz),
                np.ascontiguousarray(lzz),
                np.ascontiguousarray(vx, dtype=float),
                np.ascontiguousarray(vxx, dtype=float),
                np.ascontiguousarray(lower),
                np.ascontiguousarray(upper),
                mu,
                self.options.boxqp_iterations,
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

    def _checked_inputs(self, x0, initial_controls) -> tuple[np.ndarray, np.ndarray]:
        """``x0`` ``(n,)`` and the guess ``(N, m)`` clamped into the bounds; raises on bad ones."""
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
        return x0, np.clip(controls, self.control_lower, self.control_upper)

    def _increase_regularization(self, mu: float, delta: float) -> tuple[float, float]:
        """Tassa 2012's growth of ``mu`` after a failed backward pass or line search."""
        opts = self.options
        delta = max(opts.regularization_factor, delta * opts.regularization_factor)
        return max(opts.regularization_min, mu * delta), delta

    def _regularized_backward(self, states, controls, mu: float, delta: float):
        """The backward pass, raising ``mu`` until ``Q_uu`` is positive definite; returns
        ``(backward or None if mu passed its maximum, mu, delta)``."""
        while True:
            backward = self._backward(states, controls, mu)
            if backward is not None:
                return backward, mu, delta
            mu, delta = self._increase_regularization(mu, delta)
            if mu > self.options.regularization_max:
                return None, mu, delta

    def _line_search(self, x0, states, controls, cost: float, backward):
        """Backtracking on the feed-forward term: ``("converged", None)`` when the model
        predicts too little decrease, ``("accepted", (states, controls, cost))`` at the first
        step with enough actual decrease, else ``("rejected", None)``."""
        opts = self.options
        feedforward, gains, dv1, dv2 = backward
        for alpha in self._alphas:
            expected = -(alpha * dv1 + alpha * alpha * dv2)  # decrease the model predicts
            if alpha == self._alphas[0] and expected < opts.tolerance * max(abs(cost), 1e-12):
                return "converged", None
            trial = self._forward(x0, states, controls, feedforward, gains, alpha)
            if math.isfinite(trial[2]) and cost - trial[2] >= opts.armijo * expected:
                return "accepted", trial
        return "rejected", None

    def solve(
        self,
        x0: Sequence[float],
        initial_controls: np.ndarray,
        max_iterations: int | None = None,
        regularization: float | None = None,
        deadline: float | None = None,
    ) -> DdpResult:
        """Optimises a control sequence from ``x0``.

        Args:
            x0: Initial state ``(n,)``.
            initial_controls: Initial guess ``(N, m)``, clamped into the bounds. From the hanging
                state an all-zero guess is a stationary point: pass something nonzero.
            max_iterations: Overrides ``options.max_iterations`` (MPC passes 1 or 2).
            regularization: Starting ``mu`` (MPC passes the last tick's); default from options.
            deadline: A ``time.perf_counter()`` value: no iteration starts after it (the first
                always runs). A safety cap on wall time; the iteration budget is what makes a
                solve deterministic.

        Returns:
            The optimised plan with its gains and cost history.
        """
        opts = self.options
        x0, controls = self._checked_inputs(x0, initial_controls)
        iterations = opts.max_iterations if max_iterations is None else int(max_iterations)
        mu = opts.regularization_initial if regularization is None else float(regularization)
        delta = 1.0
        states = self.rollout(x0, controls)
        cost = float(self.cost.total(states, controls, self.dynamics.time_step))
        history = [cost]
        feedforward = np.zeros_like(controls)
        gains = np.zeros((controls.shape[0], self.dynamics.num_controls, x0.size))
        converged = deadline_hit = False
        done = 0
        for _ in range(iterations):
            if done and deadline is not None and time.perf_counter() > deadline:
                deadline_hit = True
                break
            done += 1
            backward, mu, delta = self._regularized_backward(states, controls, mu, delta)
            if backward is None:
                break
            feedforward, gains, dv1, dv2 = backward
            status, trial = self._line_search(x0, states, controls, cost, backward)
            history.append(trial[2] if status == "accepted" else cost)
            if status == "converged":
                converged = True
                break
            if status == "rejected":
                mu, delta = self._increase_regularization(mu, delta)
                if mu > opts.regularization_max:
                    break
                continue
            improvement = cost - trial[2]
            states, controls, cost = trial
            delta = min(1.0 / opts.regularization_factor, delta / opts.regularization_factor)
            mu *= delta
            if mu < opts.regularization_min:
                mu = 0.0
            if improvement < opts.tolerance * max(abs(cost), 1e-12):
                converged = True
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
            deadline_hit=deadline_hit,
        )
