"""Discretised models for the DDP solver: explicit Euler with Drake autodiff Jacobians.

``EulerDiscretization`` steps a vectorised continuous model ``x + dt f(x, u)`` and takes all
``N`` Jacobians of a horizon from one ``AutoDiffXd`` evaluation (``InitializeAutoDiff`` seeds
the whole ``(n + m, N)`` array, ``ExtractGradient`` reads the gradients back), or, given a
compiled kernel of the same derivatives (``systems.control.symbolic_jacobians``), from that.
``SystemEulerDiscretization`` does the same through any scalar-convertible Drake ``System``
(one ``EvalTimeDerivatives`` per knot). ``DiscreteDynamics`` is what the solver needs of either.
"""

import math
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np
from pydrake.autodiffutils import ExtractGradient, InitializeAutoDiff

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
            numpy's per-call overhead on 4-element arrays; without it they use ``step``.
        compiled_dynamics: Optional: the same model as a ``numba.njit`` function
            ``(x, u, parameters, out) -> None`` writing ``xdot`` into ``out`` (e.g.
            ``cartpole_dynamics_compiled``). With it (and ``DdpOptions.compiled``) the solver's
            rollouts and its ``m = 1`` backward pass run compiled
            (``systems.control.ddp_compiled``).
        parameters: The float array passed to ``compiled_dynamics`` and ``compiled_jacobians``
            (read at every call, so changing it in place changes the model).
        compiled_jacobians: Optional: a kernel ``(states, controls, parameters, time_step,
            a_out, b_out) -> None`` writing the same ``A`` and ``B`` as the autodiff path (to
            rounding), e.g. ``systems.control.symbolic_jacobians.compile_jacobians(model)``.
            With it ``jacobians`` runs the kernel unless called with ``compiled=False`` (the
            solver passes ``DdpOptions.compiled``); without it the Jacobians always come from
            ``dynamics`` through autodiff.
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
        compiled_jacobians: Callable[..., None] | None = None,
    ) -> None:
        if not (time_step > 0 and math.isfinite(time_step)):
            raise ValueError(f"time_step must be finite and > 0, got {time_step}")
        self.dynamics = dynamics
        self.float_dynamics = float_dynamics
        if compiled_dynamics is not None and parameters is None:
            raise ValueError("EulerDiscretization.compiled_dynamics needs its parameters array")
        if compiled_jacobians is not None and parameters is None:
            raise ValueError("EulerDiscretization.compiled_jacobians needs its parameters array")
        self.compiled_dynamics = compiled_dynamics
        self.compiled_jacobians = compiled_jacobians
        # Shared, never copied: a float64 array as given (numpy may hand back a new view of an
        # equal dtype, e.g. for an unpickled array, so the array itself is checked and kept).
        if parameters is not None and not (
            isinstance(parameters, np.ndarray) and parameters.dtype == np.float64
        ):
            raise ValueError(
                "EulerDiscretization.parameters must be a float64 numpy array (it is shared, "
                f"not copied), got {type(parameters).__name__}"
                + (f" of {parameters.dtype}" if isinstance(parameters, np.ndarray) else "")
            )
        self.parameters = parameters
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

    def jacobians(
        self, states: np.ndarray, controls: np.ndarray, compiled: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """``A = I + dt df/dx``, ``B = dt df/du`` at each of the ``N`` knots.

        Args:
            states: Shape ``(N, n)`` (the last state of a trajectory is not needed).
            controls: Shape ``(N, m)``.
            compiled: Run ``compiled_jacobians`` if there is one; False (or none) takes them
                from one autodiff evaluation of ``dynamics``.
        """
        n, m = self.num_states, self.num_controls
        count = states.shape[0]
        if compiled and self.compiled_jacobians is not None:
            a = np.empty((count, n, n))
            b = np.empty((count, n, m))
            self.compiled_jacobians(
                np.ascontiguousarray(states, dtype=float),
                np.ascontiguousarray(controls, dtype=float),
                self.parameters,
                self.time_step,
                a,
                b,
            )
            return a, b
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
