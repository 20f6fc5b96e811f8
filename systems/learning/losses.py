"""Heteroscedastic training losses (plain, beta-NLL, faithful) and the Gaussian NLL metric."""

import torch

from systems.learning.checks import _LOG_2PI


def _check_loss_shapes(mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor) -> None:
    if mean.ndim != 2:
        raise ValueError(f"mean must have shape (batch, output_dim), got {tuple(mean.shape)}")
    expected = tuple(mean.shape)
    if tuple(log_var.shape) != expected:
        raise ValueError(
            f"log_var must have shape {expected} (like mean), got {tuple(log_var.shape)}"
        )
    if tuple(target.shape) != expected:
        raise ValueError(
            f"target must have shape {expected} (like mean), got {tuple(target.shape)}"
        )


def heteroscedastic_loss(
    mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor
) -> torch.Tensor:
    """The paper's heteroscedastic regression loss.

    ``loss = mean_b sum_d [exp(-s_bd) (y_bd - mu_bd)^2 + s_bd]`` with ``s`` the
    log-variance. This equals ``2 * gaussian_nll - D * log(2 pi)``, i.e. twice
    the Gaussian NLL without its constant (hence ``dropout_regularizer = 2/N``).

    Args:
        mean: Predicted mean, shape ``(batch, output_dim)``.
        log_var: Predicted log-variance, same shape as ``mean``.
        target: Targets, same shape as ``mean``.

    Returns:
        0-d tensor.

    Raises:
        ValueError: If a shape is wrong (the message names the argument).
    """
    _check_loss_shapes(mean, log_var, target)
    per_elem = torch.exp(-log_var) * (target - mean).pow(2) + log_var
    return per_elem.sum(dim=1).mean()


def beta_heteroscedastic_loss(
    mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor, beta: float
) -> torch.Tensor:
    """The beta-NLL of Seitzer et al. (ICLR 2022) on the heteroscedastic loss.

    ``loss = mean_b sum_d sg(exp(beta s_bd)) [exp(-s_bd) (y_bd - mu_bd)^2 + s_bd]`` with
    ``sg`` a stop-gradient: ``beta = 0`` is :func:`heteroscedastic_loss`; ``beta = 1`` gives
    the mean the gradient of a squared error, so targets the network finds hard are not
    down-weighted by the variance it predicts for them.

    Args:
        mean: Predicted mean, shape ``(batch, output_dim)``.
        log_var: Predicted log-variance, same shape as ``mean``.
        target: Targets, same shape as ``mean``.
        beta: In ``[0, 1]``.

    Returns:
        0-d tensor.

    Raises:
        ValueError: If a shape is wrong or ``beta`` is outside ``[0, 1]``.
    """
    _check_loss_shapes(mean, log_var, target)
    if not 0.0 <= float(beta) <= 1.0:
        raise ValueError(f"beta must lie in [0, 1], got {beta!r}")
    weight = torch.exp(float(beta) * log_var.detach())
    per_elem = weight * (torch.exp(-log_var) * (target - mean).pow(2) + log_var)
    return per_elem.sum(dim=1).mean()


def faithful_heteroscedastic_loss(
    mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor
) -> torch.Tensor:
    """The faithful heteroscedastic loss of Stirn et al. (AISTATS 2023).

    ``loss = mean_b sum_d [(y_bd - mu_bd)^2 + exp(-s_bd) (y_bd - sg(mu_bd))^2 + s_bd]`` with
    ``sg`` a stop-gradient: the mean gets exactly a squared error's gradient, the
    log-variance exactly the heteroscedastic loss's (which punishes over-confidence
    exponentially, unlike beta-NLL's). Pair it with a network whose log-variance reads its
    features through a stop-gradient (``DropoutVGGConfig.faithful_variance``), so the
    variance's fit cannot reshape the features the mean is read from.

    Args:
        mean: Predicted mean, shape ``(batch, output_dim)``.
        log_var: Predicted log-variance, same shape as ``mean``.
        target: Targets, same shape as ``mean``.

    Returns:
        0-d tensor.

    Raises:
        ValueError: If a shape is wrong (the message names the argument).
    """
    _check_loss_shapes(mean, log_var, target)
    squared = (target - mean).pow(2)
    per_elem = squared + torch.exp(-log_var) * (target - mean.detach()).pow(2) + log_var
    return per_elem.sum(dim=1).mean()


def gaussian_nll(mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Gaussian negative log-likelihood in nats, summed over dims, mean over batch.

    ``mean_b sum_d 0.5 [exp(-s) (y - mu)^2 + s + log(2 pi)]``.

    Args:
        mean: Predicted mean, shape ``(batch, output_dim)``.
        log_var: Predicted log-variance, same shape as ``mean``.
        target: Targets, same shape as ``mean``.

    Returns:
        0-d tensor.

    Raises:
        ValueError: If a shape is wrong (the message names the argument).
    """
    _check_loss_shapes(mean, log_var, target)
    per_elem = 0.5 * (torch.exp(-log_var) * (target - mean).pow(2) + log_var + _LOG_2PI)
    return per_elem.sum(dim=1).mean()
