"""Sparse Spectrum Gaussian Process regression (Lazaro-Gredilla et al. 2010), with the
incremental update of Pan & Theodorou (2017): one output, Bayesian linear regression on random
Fourier features of an RBF kernel.

Features. With inputs standardised by the training data's mean and scale, ``z``, and ``m``
frequencies ``omega_j ~ N(0, I)`` drawn once from the seed, the feature map is

    ``phi(z) = sf / sqrt(m) [cos(W z); sin(W z)]``, ``W = Omega diag(1 / lengthscales)``,

so ``phi(z)' phi(z')`` is a Monte-Carlo estimate of the RBF kernel
``sf^2 exp(-|(z - z') / lengthscales|^2 / 2)``. The frequencies stay fixed while the
lengthscales move (the reparameterisation keeps the marginal likelihood smooth in them).

Posterior. With the weights' prior ``N(0, I)`` and noise variance ``sn^2``:
``A = Phi' Phi + sn^2 I``, ``alpha = A^-1 Phi' y``; the predictive mean is ``phi' alpha`` and
the variance ``sn^2 (1 + phi' A^-1 phi)``. ``A``'s lower Cholesky factor is kept, so a new
sample ``(z, y)`` is a rank-1 update of it (``cholesky_rank_one_update``, O(m^2)) and of
``Phi' y``: the model learns online as the car drives, and equals a batch refit on all the
samples (a test checks it to 1e-8).

Hyperparameters. ``fit_hyperparameters`` maximises the log marginal likelihood of
``y ~ N(0, Phi Phi' + sn^2 I)`` over ``log lengthscales``, ``log sf`` and ``log sn`` with torch's
L-BFGS (float64), written through the ``2m x 2m`` matrix ``A`` (Woodbury), so its cost is
``O(n m^2)``.

The mean is written over the scalar type (floats, ``AutoDiffXd`` and ``symbolic`` object
arrays), so an expert takes its Jacobians with Drake autodiff through it.
"""

import dataclasses
import math
from typing import Any

import numba
import numpy as np
import torch

from systems.validation import check_count, check_positive


@dataclasses.dataclass
class SsgpConfig:
    """Settings of one sparse spectrum GP.

    Attributes:
        frequencies: ``m``, random frequencies (``2m`` features).
        initial_lengthscale: Every lengthscale's start, in standardised input units.
        initial_signal_std: ``sf``'s start, in the output's units (``None``: the training
            outputs' standard deviation).
        initial_noise_std: ``sn``'s start, as a fraction of ``sf``'s start.
        fit_iterations: L-BFGS iterations of the marginal-likelihood fit (0: keep the start).
        seed: Seed of the frequencies.
    """

    frequencies: int = 100  # 200 features: a 200 x 200 Cholesky update is ~40k flops
    initial_lengthscale: float = 1.0  # one standard deviation of each input
    initial_signal_std: float | None = None
    initial_noise_std: float = 0.1
    fit_iterations: int = 100
    seed: int = 0

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        owner = "SsgpConfig"
        check_count(owner, frequencies=self.frequencies)
        check_count(owner, minimum=0, fit_iterations=self.fit_iterations)
        check_positive(
            owner,
            initial_lengthscale=self.initial_lengthscale,
            initial_noise_std=self.initial_noise_std,
        )
        if self.initial_signal_std is not None:
            check_positive(owner, initial_signal_std=self.initial_signal_std)


LOG_BOUNDS = (-7.0, 7.0)
"""Bounds of the log hyperparameters in the marginal likelihood (``sn`` >= 1e-3 ``sf`` at
worst, lengthscales within ``e^+-7`` standard deviations)."""


@numba.njit(cache=True)
def _rank_one_update(lower: np.ndarray, x: np.ndarray) -> None:
    n = x.shape[0]
    for k in range(n):
        diagonal = lower[k, k]
        radius = math.sqrt(diagonal * diagonal + x[k] * x[k])
        cosine, sine = radius / diagonal, x[k] / diagonal
        lower[k, k] = radius
        for i in range(k + 1, n):
            lower[i, k] = (lower[i, k] + sine * x[i]) / cosine
            x[i] = cosine * x[i] - sine * lower[i, k]


def cholesky_rank_one_update(lower: np.ndarray, vector: np.ndarray) -> None:
    """Turns ``lower`` (``L``, lower triangular, ``A = L L'``, float64) into the factor of
    ``A + v v'`` in place, in O(n^2) (the classic rotation-based update, compiled)."""
    if lower.dtype != np.float64 or not lower.flags.c_contiguous:
        raise ValueError("cholesky_rank_one_update needs a C-contiguous float64 factor")
    _rank_one_update(lower, np.array(vector, dtype=np.float64))


class SparseSpectrumGP:
    """One output's SSGP (see the module docstring).

    Args:
        input_dim: Size of an input.
        config: The settings (default ``SsgpConfig()``).
    """

    def __init__(self, input_dim: int, config: SsgpConfig | None = None) -> None:
        check_count("SparseSpectrumGP", input_dim=input_dim)
        self.config = SsgpConfig() if config is None else dataclasses.replace(config)
        self.config.validate()
        self.input_dim = int(input_dim)
        rng = np.random.default_rng(self.config.seed)
        self.omega = rng.standard_normal((self.config.frequencies, self.input_dim))
        self.input_mean = np.zeros(self.input_dim)
        self.input_scale = np.ones(self.input_dim)
        self.log_lengthscales = np.full(self.input_dim, math.log(self.config.initial_lengthscale))
        self.log_signal_std = 0.0
        self.log_noise_std = math.log(self.config.initial_noise_std)
        self.samples = 0
        self._lower: np.ndarray | None = None  # Cholesky factor of A
        self._projected: np.ndarray | None = None  # Phi' y
        self.weights: np.ndarray | None = None  # alpha

    # -- features -------------------------------------------------------------------------

    @property
    def num_features(self) -> int:
        """``2m``."""
        return 2 * self.config.frequencies

    @property
    def noise_variance(self) -> float:
        """``sn^2``."""
        return math.exp(2.0 * self.log_noise_std)

    def frequency_matrix(self) -> np.ndarray:
        """``W`` in the raw input units: ``Omega diag(1 / (lengthscales * input_scale))``."""
        return self.omega / (np.exp(self.log_lengthscales) * self.input_scale)

    def features(self, inputs: Any) -> np.ndarray:
        """``phi`` ``(2m, ...)`` for inputs ``(input_dim, ...)`` of any scalar type."""
        inputs = np.asarray(inputs)
        if inputs.shape[0] != self.input_dim:
            raise ValueError(
                f"SparseSpectrumGP inputs must have shape ({self.input_dim}, ...), "
                f"got {inputs.shape}"
            )
        trailing = inputs.shape[1:]
        flat = inputs.reshape(self.input_dim, -1)
        centred = flat - self.input_mean[:, None]
        angles = self.frequency_matrix() @ centred
        scale = math.exp(self.log_signal_std) / math.sqrt(self.config.frequencies)
        phi = np.concatenate([np.cos(angles), np.sin(angles)]) * scale
        return phi.reshape(self.num_features, *trailing)

    # -- fitting --------------------------------------------------------------------------

    def fit(self, inputs: np.ndarray, outputs: np.ndarray, standardise: bool = True) -> dict:
        """Sets the input scaling (if ``standardise``), fits the hyperparameters by the
        marginal likelihood (``config.fit_iterations``), then the posterior on all samples.

        Args:
            inputs: ``(n, input_dim)`` floats.
            outputs: ``(n,)`` floats.
            standardise: Set the input mean and scale from ``inputs``.

        Returns:
            ``{"log_marginal_likelihood_initial", "log_marginal_likelihood"}`` (per sample).
        """
        inputs, outputs = _checked_data(inputs, outputs, self.input_dim)
        if standardise:
            self.input_mean = inputs.mean(axis=0)
            self.input_scale = np.where(inputs.std(axis=0) > 0, inputs.std(axis=0), 1.0)
        signal = self.config.initial_signal_std
        self.log_signal_std = math.log(signal if signal is not None else max(outputs.std(), 1e-6))
        self.log_noise_std = self.log_signal_std + math.log(self.config.initial_noise_std)
        self.log_lengthscales = np.full(self.input_dim, math.log(self.config.initial_lengthscale))
        initial = self.log_marginal_likelihood(inputs, outputs)
        if self.config.fit_iterations > 0:
            self.fit_hyperparameters(inputs, outputs, self.config.fit_iterations)
        self.condition(inputs, outputs)
        return {
            "log_marginal_likelihood_initial": initial / len(outputs),
            "log_marginal_likelihood": self.log_marginal_likelihood(inputs, outputs) / len(outputs),
        }

    def condition(self, inputs: np.ndarray, outputs: np.ndarray) -> None:
        """The posterior on exactly these samples (a batch refit; hyperparameters kept)."""
        inputs, outputs = _checked_data(inputs, outputs, self.input_dim)
        phi = self.features(inputs.T)
        gram = phi @ phi.T + self.noise_variance * np.eye(self.num_features)
        self._lower = np.linalg.cholesky(gram)
        self._projected = phi @ outputs
        self.samples = len(outputs)
        self._solve()

    def update(self, inputs: np.ndarray, output: float) -> None:
        """Adds one sample ``(inputs (input_dim,), output)``: a rank-1 update, O(m^2)."""
        inputs, outputs = _checked_data(
            np.atleast_2d(inputs), np.atleast_1d(output), self.input_dim
        )
        if self._lower is None:
            self._lower = math.sqrt(self.noise_variance) * np.eye(self.num_features)
            self._projected = np.zeros(self.num_features)
        phi = self.features(inputs[0])
        cholesky_rank_one_update(self._lower, phi)
        self._projected = self._projected + phi * outputs[0]
        self.samples += 1
        self._solve()

    def posterior(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of ``(L, Phi' y)``: ``A``'s lower Cholesky factor and the projected outputs
        (what an online learner carries on from)."""
        self._require_posterior()
        return self._lower.copy(), self._projected.copy()

    def _solve(self) -> None:
        self.weights = posterior_weights(self._lower, self._projected)

    def fit_hyperparameters(self, inputs: np.ndarray, outputs: np.ndarray, iterations: int) -> None:
        """Maximises the log marginal likelihood with L-BFGS (float64 torch autograd)."""
        z = torch.as_tensor((inputs - self.input_mean) / self.input_scale, dtype=torch.float64)
        y = torch.as_tensor(outputs, dtype=torch.float64)
        omega = torch.as_tensor(self.omega, dtype=torch.float64)
        start = np.concatenate([self.log_lengthscales, [self.log_signal_std, self.log_noise_std]])
        parameters = torch.tensor(start, dtype=torch.float64, requires_grad=True)
        optimizer = torch.optim.LBFGS(
            [parameters], max_iter=iterations, line_search_fn="strong_wolfe"
        )

        def closure():
            optimizer.zero_grad()
            loss = -_torch_log_marginal_likelihood(z, y, omega, parameters) / len(y)
            loss.backward()
            return loss

        with torch.no_grad():
            start_value = float(-_torch_log_marginal_likelihood(z, y, omega, parameters) / len(y))
        best = (start_value, start)
        optimizer.step(closure)
        found = np.clip(parameters.detach().numpy(), *LOG_BOUNDS)
        with torch.no_grad():
            value = float(-_torch_log_marginal_likelihood(z, y, omega, parameters) / len(y))
        if np.all(np.isfinite(found)) and value < best[0]:
            best = (value, found)
        self.log_lengthscales = best[1][: self.input_dim].copy()
        self.log_signal_std, self.log_noise_std = float(best[1][-2]), float(best[1][-1])

    def log_marginal_likelihood(self, inputs: np.ndarray, outputs: np.ndarray) -> float:
        """``log p(y | inputs)`` under the current hyperparameters (not per sample)."""
        inputs, outputs = _checked_data(inputs, outputs, self.input_dim)
        z = torch.as_tensor((inputs - self.input_mean) / self.input_scale, dtype=torch.float64)
        parameters = torch.tensor(
            [*self.log_lengthscales, self.log_signal_std, self.log_noise_std], dtype=torch.float64
        )
        omega = torch.as_tensor(self.omega, dtype=torch.float64)
        with torch.no_grad():
            return float(
                _torch_log_marginal_likelihood(z, torch.as_tensor(outputs), omega, parameters)
            )

    # -- prediction -----------------------------------------------------------------------

    def mean(self, inputs: Any) -> Any:
        """The predictive mean ``(...)`` for inputs ``(input_dim, ...)`` of any scalar type."""
        self._require_posterior()
        phi = self.features(inputs)
        return np.tensordot(self.weights, phi, axes=(0, 0))

    def variance(self, inputs: np.ndarray) -> np.ndarray:
        """The predictive variance ``(...)`` of a new observation (floats)."""
        self._require_posterior()
        phi = np.asarray(self.features(np.asarray(inputs, dtype=float)), dtype=float)
        flat = phi.reshape(self.num_features, -1)
        half = _lower_solve(self._lower, flat)
        values = self.noise_variance * (1.0 + np.sum(half * half, axis=0))
        return values.reshape(phi.shape[1:])

    def log_likelihood(self, inputs: np.ndarray, outputs: np.ndarray) -> float:
        """Mean predictive log density of held-out samples ``(n, input_dim)``, ``(n,)``."""
        inputs, outputs = _checked_data(inputs, outputs, self.input_dim)
        mean = self.mean(inputs.T)
        variance = self.variance(inputs.T)
        return float(
            np.mean(-0.5 * (np.log(2 * math.pi * variance) + (outputs - mean) ** 2 / variance))
        )

    def _require_posterior(self) -> None:
        if self.weights is None:
            raise RuntimeError("SparseSpectrumGP has no samples yet: call fit, condition or update")


def posterior_weights(lower: np.ndarray, projected: np.ndarray) -> np.ndarray:
    """``alpha = A^-1 Phi' y`` from ``A = L L'`` by two triangular solves (O(m^2))."""
    lower = np.array(lower, dtype=float)  # a copy: torch wants writable memory
    half = _lower_solve(lower, np.array(projected, dtype=float)[:, None])
    return torch.linalg.solve_triangular(
        torch.from_numpy(lower).T, torch.from_numpy(half), upper=True
    ).numpy()[:, 0]


def _torch_log_marginal_likelihood(z, y, omega, parameters) -> torch.Tensor:
    """``log N(y | 0, Phi Phi' + sn^2 I)`` through ``A = Phi' Phi + sn^2 I`` (Woodbury).

    The log hyperparameters are clamped into ``LOG_BOUNDS`` (an L-BFGS trial step can reach
    absurd values; the clamp keeps ``A`` positive definite there, and the fit never ends
    outside it on data with any spread)."""
    parameters = torch.clamp(parameters, *LOG_BOUNDS)
    dim = omega.shape[1]
    lengthscales = torch.exp(parameters[:dim])
    signal_std, noise_std = torch.exp(parameters[dim]), torch.exp(parameters[dim + 1])
    frequencies = omega.shape[0]
    angles = z @ (omega / lengthscales).T
    phi = torch.cat([torch.cos(angles), torch.sin(angles)], dim=1) * (
        signal_std / math.sqrt(frequencies)
    )
    noise = noise_std * noise_std
    gram = phi.T @ phi + noise * torch.eye(2 * frequencies, dtype=phi.dtype)
    lower = torch.linalg.cholesky(gram)
    projected = phi.T @ y
    half = torch.linalg.solve_triangular(lower, projected[:, None], upper=False)[:, 0]
    n = y.shape[0]
    quadratic = (y @ y - half @ half) / noise
    log_det = 2.0 * torch.sum(torch.log(torch.diagonal(lower))) + (n - 2 * frequencies) * torch.log(
        noise
    )
    return -0.5 * (quadratic + log_det + n * math.log(2.0 * math.pi))


def _lower_solve(lower: np.ndarray, right: np.ndarray) -> np.ndarray:
    """``L^-1 B`` for a lower-triangular ``L`` (float64; torch's triangular solve)."""
    return torch.linalg.solve_triangular(
        torch.from_numpy(lower), torch.from_numpy(np.ascontiguousarray(right)), upper=False
    ).numpy()


def _checked_data(inputs, outputs, input_dim: int) -> tuple[np.ndarray, np.ndarray]:
    inputs = np.asarray(inputs, dtype=float)
    outputs = np.asarray(outputs, dtype=float)
    if inputs.ndim != 2 or inputs.shape[1] != input_dim:
        raise ValueError(f"SSGP inputs must have shape (n, {input_dim}), got {inputs.shape}")
    if outputs.shape != (inputs.shape[0],):
        raise ValueError(f"SSGP outputs must have shape ({inputs.shape[0]},), got {outputs.shape}")
    if not (np.all(np.isfinite(inputs)) and np.all(np.isfinite(outputs))):
        raise ValueError("SSGP inputs and outputs must be finite")
    return inputs, outputs


__all__ = ["SparseSpectrumGP", "SsgpConfig", "cholesky_rank_one_update", "posterior_weights"]
