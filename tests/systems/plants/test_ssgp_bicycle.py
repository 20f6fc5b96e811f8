"""The SSGP bicycle model: its fast paths equal the generic ones, autodiff equals finite
differences, and it learns the true accelerations."""

import numpy as np
import pytest
from pydrake.autodiffutils import ExtractGradient, InitializeAutoDiff

from systems.control.discretization import EulerDiscretization
from systems.learning.ssgp import SsgpConfig
from systems.plants.bicycle import BicycleParams
from systems.plants.ssgp_bicycle import SsgpBicycleModel, pack_layout

PARAMETERS = BicycleParams().as_vector()


@pytest.fixture(scope="module")
def model(bicycle_samples):
    inputs, accelerations = bicycle_samples(600, 0)
    fitted = SsgpBicycleModel(SsgpConfig(frequencies=30, fit_iterations=15))
    fitted.fit(inputs, accelerations + 0.02 * np.random.default_rng(1).standard_normal((600, 3)))
    return fitted


def _knots(count, seed):
    rng = np.random.default_rng(seed)
    states = np.column_stack(
        [
            rng.normal(0, 3, (count, 2)),
            rng.normal(0, 1, count),
            rng.uniform(3, 7, count),
            rng.normal(0, 0.3, count),
            rng.normal(0, 1, count),
        ]
    )
    return states, rng.uniform(-1, 1, (count, 2))


def test_jacobian_kernel_equals_drake_autodiff(model):
    states, controls = _knots(40, 2)
    autodiff = EulerDiscretization(model.dynamics, 6, 2, 0.02)
    a_ref, b_ref = autodiff.jacobians(states, controls, compiled=False)
    a, b = np.empty_like(a_ref), np.empty_like(b_ref)
    model.jacobian_kernel(states, controls, None, 0.02, a, b)
    np.testing.assert_allclose(a, a_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b, b_ref, rtol=0, atol=1e-9)


def test_autodiff_jacobians_match_central_differences(model):
    states, controls = _knots(5, 3)
    for state, control in zip(states, controls, strict=True):
        point = np.concatenate([state, control])
        values = InitializeAutoDiff(point)[:, 0]
        jacobian = ExtractGradient(np.array(list(model.dynamics(values[:6], values[6:]))))
        step = 1e-6
        numeric = np.column_stack(
            [
                (
                    model.dynamics((point + step * e)[:6], (point + step * e)[6:])
                    - model.dynamics((point - step * e)[:6], (point - step * e)[6:])
                )
                / (2 * step)
                for e in np.eye(8)
            ]
        )
        np.testing.assert_allclose(jacobian, numeric, rtol=0, atol=1e-6)


def test_float_paths_equal_the_generic_mean(model):
    states, controls = _knots(20, 4)
    batched = model.dynamics(states.T, controls.T)
    generic = np.concatenate(
        [batched[:3], model.accelerations(np.vstack([states.T[3:6], controls.T]))]
    )
    np.testing.assert_allclose(batched, generic, rtol=0, atol=1e-12)
    for k, (state, control) in enumerate(zip(states, controls, strict=True)):
        np.testing.assert_allclose(
            model.float_dynamics(list(state), list(control)), batched[:, k], rtol=0, atol=1e-12
        )


def test_the_model_learns_the_accelerations(model, bicycle_samples):
    inputs, accelerations = bicycle_samples(300, 5)
    predicted = model.accelerations(inputs.T).T
    rmse = np.sqrt(np.mean((predicted - accelerations) ** 2, axis=0))
    assert np.all(rmse < 0.25 * accelerations.std(axis=0))


def test_the_packed_vector_is_the_expert_s_parameters(model):
    packed = model.default_parameters()
    assert len(model.parameter_names) == len(packed)
    states, controls = _knots(5, 6)
    changed = packed.copy()
    changed[pack_layout(int(packed[0]))["cosine"]] *= 2.0  # the cosine weights doubled
    for state, control in zip(states, controls, strict=True):
        base = np.array(model.float_dynamics(list(state), list(control), packed))
        assert not np.allclose(model.float_dynamics(list(state), list(control), changed), base)


def test_errors_are_named(model):
    with pytest.raises(RuntimeError, match="not fitted"):
        SsgpBicycleModel().float_dynamics([0.0] * 6, [0.0, 0.0])
    with pytest.raises(ValueError, match="no parameter 'friction'"):
        model.check_parameters({"friction": 0.5})
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        SsgpBicycleModel().fit(np.zeros((4, 5)), np.zeros((4, 2)))
