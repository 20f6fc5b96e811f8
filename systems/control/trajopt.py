"""A reference solution of DDP's discretised problem by Drake's trajectory optimisation.

``solve_direct_transcription`` states the same problem ``DdpSolver`` solves — explicit Euler at
``dt`` (``DirectTranscription`` with a fixed time step uses forward Euler for continuous
systems), the same horizon, the same running and terminal cost and the same force bounds — as a
nonlinear program and hands it to IPOPT (shipped in the drake wheel). It exists to check DDP's
optimality, not to control anything.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from pydrake.planning import DirectTranscription
from pydrake.solvers import IpoptSolver, SolverOptions

from systems.control.cost import AngleAwareQuadraticCost


@dataclasses.dataclass
class TrajectoryOptimizationResult:
    """IPOPT's solution of the transcribed problem.

    Attributes:
        controls: ``(N, m)``.
        states: ``(N + 1, n)``.
        cost: The objective at the solution (same definition as ``DdpResult.cost``).
        success: Whether IPOPT reported success.
        solver_status: IPOPT's status text.
    """

    controls: np.ndarray
    states: np.ndarray
    cost: float
    success: bool
    solver_status: str


def solve_direct_transcription(
    system,
    context,
    cost: AngleAwareQuadraticCost,
    x0: np.ndarray,
    initial_controls: np.ndarray,
    time_step: float,
    control_limit: float,
    initial_states: np.ndarray | None = None,
    max_iterations: int = 3000,
) -> TrajectoryOptimizationResult:
    """Solves ``min sum_t dt l(x_t, u_t) + phi(x_N)`` s.t. Euler dynamics and ``|u| <= limit``.

    Args:
        system: A continuous-time, scalar-convertible system (e.g. ``CartPolePlant``).
        context: Its context (supplies the parameters).
        cost: The cost DDP uses.
        x0: Initial state ``(n,)``, imposed as a constraint.
        initial_controls: Initial guess ``(N, m)``: ``N`` sets the horizon.
        time_step: ``dt``.
        control_limit: Symmetric bound on every control.
        initial_states: Initial guess for the states ``(N + 1, n)`` (e.g. the rollout of
            ``initial_controls``); default ``x0`` everywhere.
        max_iterations: IPOPT's ``max_iter``.
    """
    controls = np.asarray(initial_controls, dtype=float).reshape(len(initial_controls), -1)
    horizon, num_controls = controls.shape
    x0 = np.asarray(x0, dtype=float)
    transcription = DirectTranscription(
        system, context, horizon + 1, DirectTranscription.TimeStep(time_step)
    )
    prog = transcription.prog()
    prog.AddBoundingBoxConstraint(x0, x0, transcription.initial_state())
    # (m, N + 1) and (n, N + 1) decision variables; the last input sample is unused.
    u_samples = np.column_stack([transcription.input(i) for i in range(horizon + 1)])
    x_samples = np.column_stack([transcription.state(i) for i in range(horizon + 1)])
    prog.AddBoundingBoxConstraint(
        -control_limit * np.ones(u_samples.size),
        control_limit * np.ones(u_samples.size),
        u_samples.reshape(-1),
    )
    for t in range(horizon):
        prog.AddCost(time_step * cost.running(x_samples[:, t], u_samples[:, t]))
    prog.AddCost(cost.terminal(x_samples[:, horizon]))
    states_guess = (
        np.tile(x0, (horizon + 1, 1)) if initial_states is None else np.asarray(initial_states)
    )
    prog.SetInitialGuess(x_samples, states_guess.T)
    u_guess = np.vstack([controls, controls[-1:]]).T
    prog.SetInitialGuess(u_samples, u_guess)
    solver = IpoptSolver()
    options = SolverOptions()
    options.SetOption(solver.solver_id(), "max_iter", max_iterations)
    options.SetOption(solver.solver_id(), "tol", 1e-8)
    options.SetOption(solver.solver_id(), "print_level", 0)
    with np.errstate(invalid="ignore", over="ignore"):  # IPOPT probes diverging trial points
        result = solver.Solve(prog, None, options)
    states = result.GetSolution(x_samples).T
    solved_controls = result.GetSolution(u_samples).T[:horizon]
    return TrajectoryOptimizationResult(
        controls=solved_controls,
        states=states,
        cost=float(cost.total(states, solved_controls, time_step)),
        success=result.is_success(),
        solver_status=str(result.get_solution_result()),
    )
