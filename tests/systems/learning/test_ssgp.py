"""The sparse spectrum GP: incremental equals batch, marginal likelihood fitting helps,
autodiff through the mean equals finite differences."""

import numpy as np
import pytest
from pydrake.autodiffutils import ExtractGradient, InitializeAutoDiff

from systems.learning.ssgp import SparseSpectrumGP, SsgpConfig, cholesky_rank_one_update


def _data(n, seed):
    rng = np.random.default_rng(seed)
    inputs = rng.uniform(-2, 2, (n, 3))
    outputs = np.sin(2 * inputs[:, 0]) * inputs[:, 1] + 0.3 * inputs[:, 2] ** 2
    return inputs, outputs + 0.05 * rng.standard_normal(n)


def test_rank_one_update_is_the_factor_of_the_updated_matrix():
    rng = np.random.default_rng(0)
    matrix = rng.standard_normal((30, 30))
    matrix = matrix @ matrix.T + 30 * np.eye(30)
    lower = np.linalg.cholesky(matrix)
    vector = rng.standard_normal(30)
    cholesky_rank_one_update(lower, vector)
    np.testing.assert_allclose(
        lower, np.linalg.cholesky(matrix + np.outer(vector, vector)), atol=1e-12
    )
    assert np.allclose(np.triu(lower, 1), 0.0)


def test_incremental_updates_match_a_batch_refit():
    inputs, outputs = _data(400, 1)
    online = SparseSpectrumGP(3, SsgpConfig(frequencies=40, fit_iterations=20))
    online.fit(inputs[:200], outputs[:200])
    for row, value in zip(inputs[200:], outputs[200:], strict=True):
        online.update(row, value)
    batch = SparseSpectrumGP(3, SsgpConfig(frequencies=40, fit_iterations=0))
    batch.input_mean, batch.input_scale = online.input_mean, online.input_scale
    batch.log_lengthscales = online.log_lengthscales
    batch.log_signal_std, batch.log_noise_std = online.log_signal_std, online.log_noise_std
    batch.condition(inputs, outputs)
    assert online.samples == batch.samples == 400
    np.testing.assert_allclose(online.weights, batch.weights, atol=1e-8)
    probe = _data(50, 2)[0].T
    np.testing.assert_allclose(online.mean(probe), batch.mean(probe), atol=1e-8)
    np.testing.assert_allclose(online.variance(probe), batch.variance(probe), atol=1e-8)


def test_an_empty_model_learns_from_updates_alone():
    inputs, outputs = _data(300, 4)
    model = SparseSpectrumGP(
        3, SsgpConfig(frequencies=40, fit_iterations=0, initial_lengthscale=0.5)
    )
    for row, value in zip(inputs, outputs, strict=True):
        model.update(row, value)
    test_inputs, test_outputs = _data(200, 5)
    assert (
        np.sqrt(np.mean((model.mean(test_inputs.T) - test_outputs) ** 2)) < 0.5 * test_outputs.std()
    )


def test_marginal_likelihood_fit_improves_held_out_log_likelihood():
    inputs, outputs = _data(500, 6)
    test_inputs, test_outputs = _data(300, 7)
    initial = SparseSpectrumGP(
        3, SsgpConfig(frequencies=50, fit_iterations=0, initial_lengthscale=3.0)
    )
    initial.fit(inputs, outputs)
    fitted = SparseSpectrumGP(
        3, SsgpConfig(frequencies=50, fit_iterations=50, initial_lengthscale=3.0)
    )
    result = fitted.fit(inputs, outputs)
    assert result["log_marginal_likelihood"] > result["log_marginal_likelihood_initial"]
    assert (
        fitted.log_likelihood(test_inputs, test_outputs)
        > initial.log_likelihood(test_inputs, test_outputs) + 0.5
    )


def test_autodiff_through_the_mean_matches_central_differences():
    inputs, outputs = _data(300, 8)
    model = SparseSpectrumGP(3, SsgpConfig(frequencies=40, fit_iterations=20))
    model.fit(inputs, outputs)
    rng = np.random.default_rng(9)
    for point in rng.uniform(-1.5, 1.5, (5, 3)):
        values = InitializeAutoDiff(point)
        gradient = ExtractGradient(np.atleast_1d(model.mean(values)))[0]
        step = 1e-5
        numeric = [
            (model.mean(point + step * e) - model.mean(point - step * e)) / (2 * step)
            for e in np.eye(3)
        ]
        np.testing.assert_allclose(gradient, numeric, atol=1e-6)


def test_bad_inputs_are_named():
    model = SparseSpectrumGP(3)
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        model.fit(np.zeros((5, 2)), np.zeros(5))
    with pytest.raises(ValueError, match="finite"):
        model.fit(np.full((5, 3), np.nan), np.zeros(5))
    with pytest.raises(RuntimeError, match="no samples"):
        model.mean(np.zeros(3))
    with pytest.raises(ValueError, match="frequencies"):
        SsgpConfig(frequencies=0).validate()
