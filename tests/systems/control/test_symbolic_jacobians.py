"""Compiled symbolic Jacobians: equal to autodiff, live parameters, clear errors, one build."""

import numpy as np
import pytest

from systems.control.ddp import DdpOptions, DdpSolver
from systems.control.discretization import EulerDiscretization
from systems.control.mpc import MpcConfig
from systems.control.symbolic_jacobians import (
    SymbolicJacobianError,
    build_times,
    compile_jacobians,
)
from systems.plants.cartpole import CartPoleModel
from systems.plants.pendulum import PendulumModel

DT = 0.02
KNOTS = 50


def discretization(model, parameters, kernel=None) -> EulerDiscretization:
    """The expert's discretisation of ``model`` on the shared ``parameters`` array."""
    return EulerDiscretization(
        lambda x, u: model.dynamics(x, u, parameters),
        model.num_states,
        model.num_controls,
        DT,
        parameters=parameters,
        compiled_jacobians=compile_jacobians(model) if kernel is None else kernel,
    )


def random_trajectory(model, rng):
    n, m = model.num_states, model.num_controls
    states = rng.uniform(-3.0, 3.0, size=(KNOTS, n)) * rng.uniform(0.5, 3.0, size=n)
    controls = rng.uniform(-15.0, 15.0, size=(KNOTS, m))
    return states, controls


def random_parameters(model, rng) -> np.ndarray:
    """The nominal parameters scaled by factors in [0.2, 5] (all stay valid)."""
    return model.default_parameters() * rng.uniform(0.2, 5.0, size=len(model.parameter_names))


def assert_close(got, want):
    """Equal to rounding: 1e-12 relative to each entry, or to the matrix's scale near zero."""
    scale = np.maximum(np.abs(want), np.max(np.abs(want), axis=(1, 2), keepdims=True))
    worst = np.max(np.abs(got - want) / scale)
    assert worst <= 1e-12, f"largest relative difference {worst:.3g}"


@pytest.mark.parametrize(
    "model", [CartPoleModel(), PendulumModel()], ids=lambda model: type(model).__name__
)
def test_compiled_jacobians_equal_the_autodiff_ones(model):
    rng = np.random.default_rng(4)
    for _ in range(5):
        parameters = random_parameters(model, rng)
        euler = discretization(model, parameters)
        states, controls = random_trajectory(model, rng)
        a, b = euler.jacobians(states, controls)
        a_autodiff, b_autodiff = euler.jacobians(states, controls, compiled=False)
        assert a.shape == a_autodiff.shape and b.shape == b_autodiff.shape
        assert np.abs(a - np.eye(model.num_states)).max() > 1e-3 and np.abs(b).max() > 1e-3
        assert_close(a, a_autodiff)
        assert_close(b, b_autodiff)


@pytest.mark.parametrize(
    "model", [CartPoleModel(), PendulumModel()], ids=lambda model: type(model).__name__
)
def test_changing_the_parameter_array_in_place_changes_the_jacobians(model):
    parameters = model.default_parameters()
    euler = discretization(model, parameters)
    states, controls = random_trajectory(model, np.random.default_rng(5))
    a_before, b_before = euler.jacobians(states, controls)
    parameters[0] *= 2.5  # the cart's or the pendulum's mass, as a disturbance sets it
    a_after, b_after = euler.jacobians(states, controls)
    assert np.abs(b_after - b_before).max() > 1e-4
    a_autodiff, b_autodiff = euler.jacobians(states, controls, compiled=False)
    assert_close(a_after, a_autodiff)
    assert_close(b_after, b_autodiff)
    assert np.abs(a_after - a_before).max() > 1e-6


class FloatOnlyModel(CartPoleModel):
    """A cart-pole whose dynamics turn the angle into a Python float (not symbolic-friendly)."""

    @staticmethod
    def dynamics(state, control, parameters):
        """The cart-pole's dynamics after ``float(theta)``."""
        state = np.array(state)
        state[2] = float(state[2])
        return CartPoleModel.dynamics(state, control, parameters)


class ShortModel(CartPoleModel):
    """A cart-pole whose dynamics return one entry too few."""

    @staticmethod
    def dynamics(state, control, parameters):
        """The first three entries of the cart-pole's dynamics."""
        return CartPoleModel.dynamics(state, control, parameters)[:3]


@pytest.mark.parametrize(
    "model", [FloatOnlyModel(), ShortModel()], ids=lambda model: type(model).__name__
)
def test_dynamics_that_are_not_symbolic_raise_an_error_naming_the_model(model):
    name = type(model).__name__
    with pytest.raises(SymbolicJacobianError, match=rf"^{name}\.dynamics"):
        compile_jacobians(model)


def test_the_kernel_is_built_once_per_model_class_and_sizes():
    kernel = compile_jacobians(CartPoleModel())
    assert compile_jacobians(CartPoleModel()) is kernel
    assert (CartPoleModel, 4, 1, 4) in build_times()
    assert compile_jacobians(PendulumModel()) is not kernel


def test_the_kernel_rejects_arrays_of_other_sizes():
    kernel = compile_jacobians(CartPoleModel())
    parameters = CartPoleModel().default_parameters()
    a, b = np.empty((KNOTS, 4, 4)), np.empty((KNOTS, 4, 1))
    with pytest.raises(ValueError, match="controls \\(N, 1\\)"):
        kernel(np.zeros((KNOTS, 4)), np.zeros((KNOTS - 1, 1)), parameters, DT, a, b)
    with pytest.raises(ValueError, match="parameters \\(4,\\)"):
        kernel(np.zeros((KNOTS, 4)), np.zeros((KNOTS, 1)), parameters[:3].copy(), DT, a, b)


def test_the_solver_runs_the_kernel_only_when_compiled():
    model = CartPoleModel()
    parameters = model.default_parameters()
    kernel = compile_jacobians(model)
    calls = []

    def counted(*args):
        calls.append(1)
        kernel(*args)

    x0 = np.array([0.0, 0.0, np.pi, 0.0])
    guess = MpcConfig().initial_guess()
    results = {}
    for compiled in (True, False):
        euler = discretization(model, parameters, kernel=counted)
        solver = DdpSolver(
            euler, MpcConfig().make_cost(), [-10.0], [10.0], DdpOptions(compiled=compiled)
        )
        calls.clear()
        results[compiled] = solver.solve(x0, guess, max_iterations=3)
        # One kernel call per backward pass (a regularisation retry is another pass).
        assert len(calls) >= results[compiled].iterations if compiled else not calls
    np.testing.assert_allclose(
        results[True].controls, results[False].controls, rtol=1e-7, atol=1e-7
    )
