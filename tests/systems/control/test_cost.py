"""The expert's cost: the soft state bounds (value, derivatives, symbolic form) and a plan
that respects them."""

import numpy as np
import pytest
from pydrake.symbolic import Evaluate, MakeVectorVariable

from systems.control.cost import AngleAwareQuadraticCost
from systems.control.mpc import MpcConfig

LIMITS = [1.5, np.inf, np.inf, np.inf]


def bounded_cost(weight=100.0):
    return AngleAwareQuadraticCost(
        [0.1, 0.1, 1.0, 0.1], [0.01], [10.0, 1.0, 100.0, 1.0], (2,), None, None, LIMITS, weight
    )


def test_inside_the_bounds_the_soft_bound_adds_nothing():
    states = np.array([[1.4, 3.0, 2.0, -5.0], [-1.49, 0.0, 0.1, 0.0]])
    controls = np.zeros((2, 1))
    free = bounded_cost(0.0)
    np.testing.assert_array_equal(
        bounded_cost().running(states, controls), free.running(states, controls)
    )


@pytest.mark.parametrize("x", [1.8, -2.3])
def test_beyond_a_bound_value_gradient_and_hessian_match_the_quadratic_excess(x):
    state = np.array([[x, 0.2, 0.3, 0.0]])
    controls = np.zeros((1, 1))
    bounded, free = bounded_cost(), bounded_cost(0.0)
    excess = abs(x) - 1.5
    extra = bounded.running(state, controls) - free.running(state, controls)
    np.testing.assert_allclose(extra, 0.5 * 100.0 * excess**2, rtol=1e-12)
    lx, _, lxx, _ = bounded.running_derivatives(state, controls)
    lx0, _, lxx0, _ = free.running_derivatives(state, controls)
    np.testing.assert_allclose(lx[0, 0] - lx0[0, 0], 100.0 * excess * np.sign(x), rtol=1e-12)
    assert lxx[0, 0, 0] - lxx0[0, 0, 0] == 100.0
    step = 1e-6  # the gradient is the value's derivative
    plus, minus = state.copy(), state.copy()
    plus[0, 0] += step
    minus[0, 0] -= step
    numeric = (bounded.running(plus, controls) - bounded.running(minus, controls)) / (2 * step)
    np.testing.assert_allclose(lx[0, 0], numeric[0], rtol=1e-6)


def test_the_symbolic_cost_equals_the_numeric_one():
    cost = bounded_cost()
    x = MakeVectorVariable(4, "x")
    expression = cost.terminal(x)
    for value in ([2.0, 0.1, 0.4, 0.0], [0.5, 0.0, 3.0, 1.0]):
        environment = dict(zip(x, value, strict=True))
        symbolic = Evaluate(np.array([expression]), environment)[0, 0]
        assert symbolic == pytest.approx(float(cost.terminal(np.array(value))), rel=1e-12)


@pytest.mark.parametrize(
    "kwargs, field",
    [({"state_limits": [1.5, 1.0]}, "state_limits"), ({"limit_weight": -1.0}, "limit_weight")],
)
def test_bad_bounds_name_their_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        MpcConfig(**kwargs).validate()


@pytest.mark.parametrize("weight", [100.0, 37.3, 0.0])
def test_the_compiled_terms_equal_the_numpy_terms_bit_for_bit(weight):
    cost = bounded_cost(weight)
    rng = np.random.default_rng(0)
    for index, shape in enumerate([(51, 4), (4,), (3, 7, 4)] * 40):
        states = rng.normal(size=shape) * [0.1, 1.0, 3.0, 30.0][index % 4]
        states[..., 1] = 0.0 if index % 5 == 0 else states[..., 1]  # exact zeros: sign(0)
        for weights in (cost.state_weights, cost.terminal_weights):
            numpy_terms = cost._numpy_terms(states, weights)
            compiled = cost._compiled_terms(states, weights)
            for expected, got in zip(numpy_terms, compiled, strict=True):
                assert np.shape(got) == np.shape(expected)
                assert np.array_equal(got, expected)
