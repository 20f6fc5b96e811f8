"""DDP: autodiff Jacobians, offline swing-up optimality against IPOPT, bounds, box QP."""

import numpy as np
import pytest

from systems.control import ddp_compiled
from systems.control.cost import AngleAwareQuadraticCost
from systems.control.ddp import DdpOptions, DdpSolver, _box_qp
from systems.control.discretization import EulerDiscretization, SystemEulerDiscretization
from systems.control.mpc import MpcConfig
from systems.control.trajopt import solve_direct_transcription
from systems.plants.cartpole import (
    CartPoleParams,
    CartPolePlant,
    cartpole_dynamics,
    cartpole_dynamics_compiled,
    cartpole_dynamics_floats,
)

DT = 0.02


def cartpole_model():
    parameters = CartPoleParams().as_vector()
    return EulerDiscretization(lambda x, u: cartpole_dynamics(x, u[0], parameters), 4, 1, DT)


def central_differences(step, x, u, eps=1e-6):
    n, m = x.size, u.size
    a, b = np.zeros((n, n)), np.zeros((n, m))
    for i in range(n):
        e = np.zeros(n)
        e[i] = eps
        a[:, i] = (step(x + e, u) - step(x - e, u)) / (2 * eps)
    for j in range(m):
        e = np.zeros(m)
        e[j] = eps
        b[:, j] = (step(x, u + e) - step(x, u - e)) / (2 * eps)
    return a, b


@pytest.mark.parametrize("model_kind", ["vectorised", "system"])
def test_autodiff_jacobians_equal_central_differences(model_kind):
    rng = np.random.default_rng(1)
    states = rng.uniform([-2, -3, -np.pi, -6], [2, 3, np.pi, 6], size=(50, 4))
    controls = rng.uniform(-10, 10, size=(50, 1))
    if model_kind == "vectorised":
        model = cartpole_model()
    else:
        plant = CartPolePlant()
        model = SystemEulerDiscretization(plant, plant.CreateDefaultContext(), DT)
    a, b = model.jacobians(states, controls)
    assert a.shape == (50, 4, 4) and b.shape == (50, 4, 1)
    for k in range(50):
        a_fd, b_fd = central_differences(model.step, states[k], controls[k])
        scale_a = np.maximum(np.abs(a_fd), 1.0)
        scale_b = np.maximum(np.abs(b_fd), 1.0)
        assert np.max(np.abs(a[k] - a_fd) / scale_a) < 1e-6
        assert np.max(np.abs(b[k] - b_fd) / scale_b) < 1e-6


def test_jacobians_follow_the_model_parameters():
    heavy = CartPoleParams().as_vector()
    light = heavy.copy()
    light[0] = 0.1
    state, control = np.array([[0.0, 0.0, 0.2, 0.0]]), np.array([[1.0]])
    _, b_heavy = EulerDiscretization(
        lambda x, u: cartpole_dynamics(x, u[0], heavy), 4, 1, DT
    ).jacobians(state, control)
    _, b_light = EulerDiscretization(
        lambda x, u: cartpole_dynamics(x, u[0], light), 4, 1, DT
    ).jacobians(state, control)
    assert b_light[0, 1, 0] > 5 * b_heavy[0, 1, 0]


def make_solver(horizon=100):  # offline checks use a 2 s horizon
    config = MpcConfig(horizon=horizon)
    return config, DdpSolver(cartpole_model(), config.make_cost(), [-10.0], [10.0])


def test_offline_swing_up_reaches_upright_within_2_percent_of_ipopt():
    config, solver = make_solver()
    x0 = np.array([0.0, 0.0, np.pi, 0.0])
    guess = config.initial_guess()
    result = solver.solve(x0, guess, max_iterations=300)
    wrapped = (result.states[-1, 2] + np.pi) % (2 * np.pi) - np.pi
    assert result.converged
    assert abs(wrapped) < 0.1
    assert np.all(np.abs(result.controls) <= 10.0 + 1e-12)
    assert np.all(np.diff(result.cost_history) <= 1e-12)  # accepted steps never raise the cost
    plant = CartPolePlant()
    reference = solve_direct_transcription(
        plant,
        plant.CreateDefaultContext(),
        config.make_cost(),
        x0,
        guess,
        DT,
        10.0,
        initial_states=solver.rollout(x0, guess),
        max_iterations=300,
    )
    # Score IPOPT's controls by rolling them out in the Euler model (no constraint slack).
    reference_cost = solver.cost.total(
        solver.rollout(x0, reference.controls), reference.controls, DT
    )
    assert result.cost <= 1.02 * reference_cost


def test_solution_is_stationary_for_the_free_controls():
    config, solver = make_solver(horizon=100)
    x0 = np.array([0.0, 0.0, np.pi, 0.0])
    result = solver.solve(x0, config.initial_guess(), max_iterations=300)

    def total(controls):
        return solver.cost.total(solver.rollout(x0, controls), controls, DT)

    free = np.flatnonzero(np.abs(result.controls[:, 0]) < 9.99)
    gradient = []
    for t in free[:20]:
        e = np.zeros_like(result.controls)
        e[t] = 1e-6
        gradient.append((total(result.controls + e) - total(result.controls - e)) / 2e-6)
    assert len(gradient) >= 5
    assert np.max(np.abs(gradient)) < 1e-2


def test_box_qp_satisfies_kkt_conditions():
    rng = np.random.default_rng(3)
    for _ in range(20):
        m = 3
        root = rng.normal(size=(m, m))
        hessian = root @ root.T + 0.1 * np.eye(m)
        gradient = rng.normal(size=m) * 5
        lower, upper = -np.ones(m), np.ones(m)
        k, free = _box_qp(hessian, gradient, lower, upper, np.zeros(m), 100)
        grad = hessian @ k + gradient
        assert np.all(k >= lower - 1e-12) and np.all(k <= upper + 1e-12)
        np.testing.assert_allclose(grad[free], 0.0, atol=1e-8)
        at_lower = np.isclose(k, lower) & ~free
        at_upper = np.isclose(k, upper) & ~free
        assert np.all(grad[at_lower] >= -1e-8) and np.all(grad[at_upper] <= 1e-8)


def test_two_input_bounded_problem_respects_bounds():
    # A planar double integrator with two forces, bounded at 1: box-QP path (m > 1).
    def dynamics(x, u):
        return np.array([x[2], x[3], u[0], u[1]])

    model = EulerDiscretization(dynamics, 4, 2, 0.05)
    cost = AngleAwareQuadraticCost([1, 1, 0.1, 0.1], [0.01, 0.01], [100, 100, 10, 10])
    solver = DdpSolver(model, cost, [-1.0, -1.0], [1.0, 1.0])
    result = solver.solve([3.0, -2.0, 0.0, 0.0], np.zeros((40, 2)), max_iterations=100)
    assert np.all(np.abs(result.controls) <= 1.0 + 1e-12)
    assert np.any(np.isclose(np.abs(result.controls), 1.0))  # the bound is active somewhere
    assert result.cost < 0.5 * result.cost_history[0]


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"max_iterations": 0}, "max_iterations"),
        ({"tolerance": 0.0}, "tolerance"),
        ({"line_search_steps": ()}, "line_search_steps"),
    ],
)
def test_bad_options_raise_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        DdpSolver(cartpole_model(), MpcConfig().make_cost(), [-10], [10], DdpOptions(**kwargs))


def test_bad_solve_inputs_raise():
    _, solver = make_solver(horizon=10)
    with pytest.raises(ValueError, match="x0"):
        solver.solve([0.0, np.nan, 0.0, 0.0], np.zeros((10, 1)))
    with pytest.raises(ValueError, match="initial_controls"):
        solver.solve([0.0, 0.0, 0.0, 0.0], np.zeros((10, 3)))


def cartpole_model_with_floats(compiled: bool = False):
    """The cart-pole model with its float path, and with its compiled path if ``compiled``."""
    parameters = CartPoleParams().as_vector()
    floats = parameters.tolist()
    extra = {}
    if compiled:
        extra = {"compiled_dynamics": cartpole_dynamics_compiled, "parameters": parameters}
    return EulerDiscretization(
        lambda x, u: cartpole_dynamics(x, u[0], parameters),
        4,
        1,
        DT,
        float_dynamics=lambda x, u: cartpole_dynamics_floats(x, u[0], floats),
        **extra,
    )


def test_float_rollouts_match_the_array_path():
    model = cartpole_model_with_floats()
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = rng.normal(size=4) * [1, 1, 3, 3]
        u = rng.uniform(-10, 10, size=1)
        # The same IEEE operations: bit-identical, not merely close.
        assert model.step_floats(x.tolist(), u.tolist()) == model.step(x, u).tolist()
    solver_floats = DdpSolver(model, MpcConfig().make_cost(), [-10.0], [10.0])
    solver_arrays = DdpSolver(cartpole_model(), MpcConfig().make_cost(), [-10.0], [10.0])
    for _ in range(10):
        x0 = rng.normal(size=4) * [1, 1, 3, 3]
        guess = rng.normal(size=(50, 1)) * 5
        fast = solver_floats.solve(x0, guess, max_iterations=5)
        slow = solver_arrays.solve(x0, guess, max_iterations=5)
        # Only the feedback dot product's summation order differs between the two paths.
        np.testing.assert_allclose(fast.controls, slow.controls, rtol=1e-7, atol=1e-7)
        assert fast.cost == pytest.approx(slow.cost, rel=1e-9)
        assert fast.iterations == slow.iterations


def test_a_diverging_float_rollout_is_rejected_not_raised():
    solver = DdpSolver(cartpole_model_with_floats(), MpcConfig().make_cost(), [-1e308], [1e308])
    x0 = np.array([0.0, 0.0, np.pi, 0.0])
    states = solver.rollout(x0, np.full((50, 1), 1e308))
    assert np.isnan(states[-1]).all()  # math.sin of an infinite angle ends the rollout
    nominal = solver.rollout(x0, np.zeros((50, 1)))
    feedforward = np.full((50, 1), 1e308)
    gains = np.zeros((50, 1, 4))
    _, _, cost = solver._forward(x0, nominal, np.zeros((50, 1)), feedforward, gains, 1.0)
    assert cost == np.inf


def test_compiled_dynamics_are_bit_identical_to_the_float_path():
    rng = np.random.default_rng(5)
    parameters = np.array([0.3, 0.1, 0.5, 9.8])
    out = np.empty(4)
    for _ in range(50):
        x = rng.normal(size=4) * [1, 1, 3, 8]
        u = rng.uniform(-10, 10, size=1)
        cartpole_dynamics_compiled(x, u, parameters, out)
        assert out.tolist() == cartpole_dynamics_floats(
            x.tolist(), float(u[0]), [0.3, 0.1, 0.5, 9.8]
        )


def test_compiled_solver_matches_the_interpreted_one():
    model = cartpole_model_with_floats(compiled=True)
    cost = MpcConfig().make_cost()
    compiled = DdpSolver(model, cost, [-10.0], [10.0], DdpOptions(compiled=True))
    interpreted = DdpSolver(model, cost, [-10.0], [10.0], DdpOptions(compiled=False))
    rng = np.random.default_rng(8)
    for _ in range(8):
        x0 = rng.normal(size=4) * [1, 1, 3, 3]
        guess = rng.normal(size=(50, 1)) * 5
        # Rollouts: the same operations in the same order, so bit-identical.
        np.testing.assert_array_equal(compiled.rollout(x0, guess), interpreted.rollout(x0, guess))
        fast = compiled.solve(x0, guess, max_iterations=5)
        slow = interpreted.solve(x0, guess, max_iterations=5)
        # The backward pass's small matrix products sum in another order than BLAS.
        np.testing.assert_allclose(fast.controls, slow.controls, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(fast.feedback_gains, slow.feedback_gains, rtol=1e-7, atol=1e-7)
        assert fast.cost == pytest.approx(slow.cost, rel=1e-12)
        assert fast.iterations == slow.iterations
    # The model's parameters are read at every call: changing them in place changes the plan.
    x0 = np.array([0.0, 0.0, np.pi, 0.0])
    guess = np.ones((50, 1))
    before = compiled.rollout(x0, guess)
    model.parameters[0] = 0.2
    after = compiled.rollout(x0, guess)
    assert not np.array_equal(after, before)
    for t in range(50):  # the array path reads the same (changed) parameter array
        np.testing.assert_array_equal(after[t + 1], model.step(after[t], guess[t]))


def test_a_diverging_compiled_rollout_is_rejected():
    solver = DdpSolver(
        cartpole_model_with_floats(compiled=True), MpcConfig().make_cost(), [-1e308], [1e308]
    )
    x0 = np.array([0.0, 0.0, np.pi, 0.0])
    states = solver.rollout(x0, np.full((50, 1), 1e308))
    assert np.isnan(states[-1]).all()
    nominal = solver.rollout(x0, np.zeros((50, 1)))
    feedforward = np.full((50, 1), 1e308)
    gains = np.zeros((50, 1, 4))
    _, _, cost = solver._forward(x0, nominal, np.zeros((50, 1)), feedforward, gains, 1.0)
    assert cost == np.inf


def test_compiled_model_needs_a_shared_float_parameter_array():
    with pytest.raises(ValueError, match="parameters"):
        EulerDiscretization(
            cartpole_dynamics, 4, 1, DT, compiled_dynamics=cartpole_dynamics_compiled
        )
    with pytest.raises(ValueError, match="parameters must be a float64 numpy array"):
        EulerDiscretization(
            cartpole_dynamics,
            4,
            1,
            DT,
            compiled_dynamics=cartpole_dynamics_compiled,
            parameters=[1.0, 0.1, 0.5, 9.8],
        )


def test_scalar_control_recursion_matches_the_general_one():
    # The m = 1 fast path of the backward pass against the general box-QP recursion, with
    # knots where the bounds bind (large feed-forward) and where they do not.
    solver = DdpSolver(cartpole_model_with_floats(), MpcConfig().make_cost(), [-10.0], [10.0])
    rng = np.random.default_rng(11)
    for _ in range(6):
        x0 = rng.normal(size=4) * [1, 1, 3, 3]
        controls = np.clip(rng.normal(size=(50, 1)) * 8, -10, 10)
        states = solver.rollout(x0, controls)
        a, b = solver.dynamics.jacobians(states[:-1], controls)
        lx, lu, lxx, luu = solver.cost.running_derivatives(states[:-1], controls)
        vx, vxx = solver.cost.terminal_derivatives(states[-1])
        f = np.concatenate([a, b], axis=2)
        lz = np.concatenate([lx, lu], axis=1) * DT
        lzz = np.zeros((50, 5, 5))
        lzz[:, :4, :4] = lxx * DT
        lzz[:, 4:, 4:] = luu * DT
        args = (f, np.transpose(f, (0, 2, 1)), lz, lzz, vx, vxx, -10.0 - controls, 10.0 - controls)
        fast = solver._backward_scalar_control(*args, 1e-3)
        general = solver._backward_general(*args, 1e-3)
        clamped = (fast[1][:, 0] == 0).all(axis=1)
        assert clamped.any() and not clamped.all()  # both branches are exercised
        for got, want in zip(fast, general, strict=True):
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
        # The compiled kernel of the same recursion (DdpOptions.compiled).
        *kernel, positive = ddp_compiled.backward_scalar_control(*args[:1], *args[2:], 1e-3)
        assert positive
        for got, want in zip(kernel, fast, strict=True):
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
        # A Q_uu that regularisation cannot make positive: both report it.
        assert solver._backward_scalar_control(*args, -1e9) is None
        assert not ddp_compiled.backward_scalar_control(*args[:1], *args[2:], -1e9)[-1]


def test_compiled_box_qp_matches_the_interpreted_one():
    rng = np.random.default_rng(4)
    for _ in range(30):
        m = int(rng.integers(2, 4))
        root = rng.normal(size=(m, m))
        hessian = root @ root.T + 0.1 * np.eye(m)
        gradient = rng.normal(size=m) * 5
        lower, upper = -np.ones(m), np.ones(m)
        start = rng.uniform(-1, 1, m)
        want, want_free = _box_qp(hessian, gradient, lower, upper, start, 100)
        got, got_free = ddp_compiled.box_qp(hessian, gradient, lower, upper, start, 100)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(got_free, want_free)


def test_compiled_general_recursion_matches_the_interpreted_one():
    # Two bounded inputs (a planar double integrator): the m > 1 box-QP recursion compiled
    # against DdpSolver._backward_general, with knots where the bounds bind and where not.
    def dynamics(x, u):
        return np.array([x[2], x[3], u[0], u[1]])

    model = EulerDiscretization(dynamics, 4, 2, 0.05)
    cost = AngleAwareQuadraticCost([1, 1, 0.1, 0.1], [0.01, 0.01], [100, 100, 10, 10])
    solver = DdpSolver(model, cost, [-1.0, -1.0], [1.0, 1.0])
    rng = np.random.default_rng(12)
    clamped_rows = []
    for scale in (0.1, 0.3, 1.0, 3.0, 10.0):
        controls = np.clip(rng.normal(size=(40, 2)) * 0.5, -1, 1)
        states = solver.rollout(rng.normal(size=4) * scale, controls)
        a, b = model.jacobians(states[:-1], controls)
        lx, lu, lxx, luu = cost.running_derivatives(states[:-1], controls)
        vx, vxx = cost.terminal_derivatives(states[-1])
        f = np.concatenate([a, b], axis=2)
        lz = np.concatenate([lx, lu], axis=1) * 0.05
        lzz = np.zeros((40, 6, 6))
        lzz[:, :4, :4], lzz[:, 4:, 4:] = lxx * 0.05, luu * 0.05
        bounds = (-1.0 - controls, 1.0 - controls)
        want = solver._backward_general(
            f, np.transpose(f, (0, 2, 1)), lz, lzz, vx, vxx, *bounds, 1e-3
        )
        *got, positive = ddp_compiled.backward_general(
            f, lz, lzz, np.ascontiguousarray(vx), np.ascontiguousarray(vxx), *bounds, 1e-3, 100
        )
        assert positive
        clamped_rows.append((want[1] == 0).all(axis=2))
        for value, reference in zip(got, want, strict=True):
            np.testing.assert_allclose(value, reference, rtol=1e-9, atol=1e-9)
    clamped = np.concatenate(clamped_rows)
    assert clamped.any() and not clamped.all()  # both branches are exercised
