"""Training a Bayesian policy: ``TrainingConfig``, ``train_bayesian_policy`` and its result."""

import copy
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from systems.learning.devices import random_devices, resolve_device
from systems.learning.dropout import (
    concrete_dropout_layers,
    dropout_sampling,
    set_dropout_sampling,
    set_regularizers,
    total_regularization,
)
from systems.learning.losses import (
    beta_heteroscedastic_loss,
    faithful_heteroscedastic_loss,
    gaussian_nll,
    heteroscedastic_loss,
)
from systems.learning.models.mlp import BayesianMLP, BayesianMLPConfig, NormalizedPolicy
from systems.validation import (
    check_between,
    check_choice,
    check_count,
    check_positive,
    check_probability,
)


@dataclass
class TrainingConfig:
    """Hyper-parameters of :func:`train_bayesian_policy`.

    Args:
        validation_fraction: Fraction of samples held out for early stopping.
        batch_size: Minibatch size.
        max_epochs: Upper bound on training epochs.
        learning_rate: Adam learning rate.
        patience: Stop after this many epochs without a new best validation NLL.
        length_scale: Prior length-scale ``l``; ``weight_regularizer = l**2 / N``.
        eval_batch_size: Chunk size for validation forward passes.
        observation_normalization: ``"per_feature"``: each input feature by its own training
            mean/std (state vectors); ``"global"``: one mean/std over all features (images:
            a pixel that never changed in training must not be divided by a tiny std).
        learning_rate_schedule: ``"constant"``: Adam at ``learning_rate`` throughout;
            ``"cosine"``: annealed from ``learning_rate`` towards 0 over ``max_epochs``, per
            minibatch (``torch.optim.lr_scheduler.CosineAnnealingLR``). Annealing lets noisy
            minibatch gradients (small batches, dropout masks, heteroscedastic weights) settle
            instead of the weights wandering around the optimum. ``"one_cycle"``: Smith's
            one-cycle policy (``torch.optim.lr_scheduler.OneCycleLR`` with its defaults:
            ``learning_rate`` is the peak, reached after 30 % of the steps from a 25x lower
            start, then annealed far below the start; Adam's beta1 cycles 0.95 -> 0.85 ->
            0.95). It fits image regressors to fine detail better than cosine (measured on
            the cart-pole perception: thetadot near upright R^2 0.73 vs 0.50).
        snapshot_interval: Keep a copy of the weights every this many epochs in
            ``TrainingResult.snapshots`` (0: none), for a selection by another criterion than
            the validation NLL (e.g. closed-loop success).
        nll_beta: 0: the paper's heteroscedastic loss. ``beta`` in ``(0, 1]``: the beta-NLL of
            Seitzer et al. (ICLR 2022), each sample's term weighted by its own predicted
            variance to the power ``beta``, held constant in the gradient
            (:func:`beta_heteroscedastic_loss`). The plain loss lets a network give up on
            hard targets by predicting a large variance for them; with ``beta = 1`` the mean
            gets the gradient of a squared error while the variance is still learned.
        loss: ``"heteroscedastic"``: the paper's loss (or beta-NLL, see ``nll_beta``);
            ``"faithful"``: :func:`faithful_heteroscedastic_loss` (``nll_beta`` must be 0),
            for a network whose variance reads its features through a stop-gradient.
        memory_format: ``"contiguous"``: image batches in torch's default NCHW layout;
            ``"channels_last"``: the network's convolution weights and the image tensors in
            NHWC (``torch.channels_last``), where the CPU's convolution and pooling kernels
            are faster (``safe-mpc-benchmark --sections vision_training``). The same
            arithmetic summed in another order: the first step's loss agrees to rounding,
            the weights then drift apart as any two runs' on different hardware would. Only
            4-D (image) inputs are affected.
    """

    validation_fraction: float = 0.2  # standard 80/20 split; enough held-out data for a stable NLL
    batch_size: int = (
        256  # large enough for a smooth NLL gradient, small enough for many steps/epoch
    )
    max_epochs: int = 300  # MLP on expert rollouts converges well before this; a safety cap
    learning_rate: float = 1e-3  # Adam's default, robust for small MLPs on normalised data
    patience: int = 20  # tolerates validation-NLL noise from dropout while stopping overfitting
    length_scale: float = 1e-4  # Gal's reference prior length-scale (wr = l^2/N: very weak decay)
    eval_batch_size: int = 4096  # validation in few chunks; bounds memory for large data sets
    observation_normalization: str = "per_feature"  # state vectors; "global" for images
    learning_rate_schedule: str = "constant"  # "cosine"/"one_cycle" anneal over max_epochs
    snapshot_interval: int = 0  # no snapshots: the best validation NLL is returned
    nll_beta: float = 0.0  # the paper's loss
    loss: str = "heteroscedastic"  # the paper's loss
    memory_format: str = "contiguous"  # torch's default layout

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming the first bad field (also run by the trainer, since
        ``yaml_load_typed`` sets fields after construction)."""
        owner = "TrainingConfig"
        check_probability(owner, validation_fraction=self.validation_fraction)
        check_count(
            owner,
            batch_size=self.batch_size,
            max_epochs=self.max_epochs,
            patience=self.patience,
            eval_batch_size=self.eval_batch_size,
        )
        check_positive(owner, learning_rate=self.learning_rate, length_scale=self.length_scale)
        check_choice(
            owner,
            "observation_normalization",
            self.observation_normalization,
            ("per_feature", "global"),
        )
        check_count(owner, minimum=0, snapshot_interval=self.snapshot_interval)
        check_choice(
            owner,
            "learning_rate_schedule",
            self.learning_rate_schedule,
            ("constant", "cosine", "one_cycle"),
        )
        check_between(owner, 0.0, 1.0, nll_beta=self.nll_beta)
        check_choice(owner, "loss", self.loss, ("heteroscedastic", "faithful"))
        check_choice(owner, "memory_format", self.memory_format, ("contiguous", "channels_last"))
        if self.loss == "faithful" and self.nll_beta != 0:
            raise ValueError(
                f"{owner}.nll_beta must be 0 with loss 'faithful', got {self.nll_beta!r}"
            )


@dataclass
class TrainingHistory:
    """Per-epoch training record (index ``i`` is epoch ``epoch[i]``, 1-based).

    Args:
        epoch: Epoch numbers.
        train_loss: Mean over minibatches of heteroscedastic loss + regulariser
            (normalised units).
        train_nll: Mean over minibatches of the data term alone: the heteroscedastic loss (or
            beta-NLL), or with ``loss = "faithful"`` the faithful loss (squared error + NLL).
        val_nll: Validation Gaussian NLL (nats, raw units, dropout off).
        dropout_probabilities: Drop probability of each layer after the epoch.
        learning_rate: Adam's learning rate at the end of the epoch (see
            ``TrainingConfig.learning_rate_schedule``).
    """

    epoch: list[int] = field(default_factory=list)
    train_loss: list[float] = field(default_factory=list)
    train_nll: list[float] = field(default_factory=list)
    val_nll: list[float] = field(default_factory=list)
    dropout_probabilities: list[list[float]] = field(default_factory=list)
    learning_rate: list[float] = field(default_factory=list)

    def to_dict(self) -> dict[str, list]:
        """Plain-type copy (suitable for a checkpoint's ``extra``).

        Returns:
            Dictionary of lists.
        """
        return copy.deepcopy(asdict(self))


@dataclass
class TrainingResult:
    """Outcome of :func:`train_bayesian_policy`.

    Args:
        model: Trained policy mapping raw observations to raw-unit ``(mean, log_var)``,
            holding the best-validation weights.
        history: Per-epoch record.
        best_epoch: 1-based epoch with the lowest validation NLL.
        epochs_run: Number of epochs trained.
        stopped_early: Whether patience ended training before ``max_epochs``.
        dropout_probabilities: Drop probabilities of the returned model.
        val_nll: Validation NLL of the returned model (nats, raw units).
        num_train: Training-set size ``N`` used for the regularisers.
        num_val: Validation-set size.
        train_indices: Row indices of the training split.
        val_indices: Row indices of the validation split.
        snapshots: Epoch -> the core's weights (``state_dict`` copies) after that epoch, every
            ``TrainingConfig.snapshot_interval`` epochs; load one with
            :meth:`TrainingResult.policy_at`.
    """

    model: NormalizedPolicy
    history: TrainingHistory
    best_epoch: int
    epochs_run: int
    stopped_early: bool
    dropout_probabilities: list[float]
    val_nll: float
    num_train: int
    num_val: int
    train_indices: np.ndarray
    val_indices: np.ndarray
    snapshots: dict[int, dict[str, torch.Tensor]] = field(default_factory=dict)

    def policy_at(self, epoch: int) -> NormalizedPolicy:
        """A copy of ``model`` holding the weights snapshotted after ``epoch`` (eval mode)."""
        if epoch not in self.snapshots:
            raise ValueError(f"no snapshot of epoch {epoch}; have {sorted(self.snapshots)}")
        policy = copy.deepcopy(self.model)
        policy.core.load_state_dict(self.snapshots[epoch])
        policy.eval()
        return policy


ModelSpec = nn.Module | BayesianMLPConfig | Callable[[float, float], nn.Module]


def _build_core(
    spec: ModelSpec, weight_regularizer: float, dropout_regularizer: float
) -> nn.Module:
    if isinstance(spec, nn.Module):
        core = spec
        set_regularizers(core, weight_regularizer, dropout_regularizer)
    elif isinstance(spec, BayesianMLPConfig):
        core = BayesianMLP(
            config=replace(
                spec,
                weight_regularizer=weight_regularizer,
                dropout_regularizer=dropout_regularizer,
            )
        )
    elif callable(spec):
        core = spec(weight_regularizer, dropout_regularizer)
        if not isinstance(core, nn.Module):
            raise TypeError(f"model factory must return an nn.Module, got {type(core).__name__}")
        set_regularizers(core, weight_regularizer, dropout_regularizer)
    else:
        raise TypeError(
            "model must be an nn.Module, a BayesianMLPConfig or a factory "
            f"(weight_regularizer, dropout_regularizer) -> nn.Module; got {type(spec).__name__}"
        )
    if not concrete_dropout_layers(core):
        raise ValueError("model has no ConcreteDropout layers")
    return core


def _std_floor(std: np.ndarray) -> np.ndarray:
    return np.where(std > 1e-8, std, 1.0)


def _evaluate_nll(policy: nn.Module, obs: torch.Tensor, tgt: torch.Tensor, chunk: int) -> float:
    total = 0.0
    with dropout_sampling(policy, False), torch.inference_mode():
        for start in range(0, obs.shape[0], chunk):
            mean, log_var = policy(obs[start : start + chunk])
            n = mean.shape[0]
            total += float(gaussian_nll(mean, log_var, tgt[start : start + chunk])) * n
    return total / obs.shape[0]


def train_bayesian_policy(
    model: ModelSpec,
    observations: np.ndarray,
    targets: np.ndarray,
    config: TrainingConfig,
    seed: int,
    progress: bool = True,
    device: str | torch.device = "cpu",
) -> TrainingResult:
    """Train a concrete-dropout heteroscedastic policy by imitation.

    Steps: a seeded random train/validation split; observation and target
    mean/std from the *training* split (std floored to 1 where ~0); the
    regularisers set from the training-set size ``N`` (``wr = l**2 / N``,
    ``dr = 2 / N``); Adam on ``heteroscedastic_loss + regularization`` in
    normalised units; after each epoch the validation Gaussian NLL in raw
    units with dropout sampling off; early stopping with ``patience`` and
    restoration of the best weights. The result wraps the network in a
    :class:`NormalizedPolicy`. All randomness (init, split, shuffling, masks)
    derives from ``seed``; the caller's global torch RNG state is preserved.

    Args:
        model: A network in normalised units (trained in place; its regularisers
            are overwritten), a :class:`BayesianMLPConfig`, a factory
            ``(weight_regularizer, dropout_regularizer) -> nn.Module``, or a trained
            :class:`NormalizedPolicy` to fine-tune: its core is trained in place and
            its observation and target scaling are kept (new statistics would shift
            what the trained weights see and predict).
        observations: Array of shape ``(num_samples, obs_dim)``.
        targets: Array of shape ``(num_samples, output_dim)``.
        config: Training hyper-parameters.
        seed: Seed for all randomness.
        progress: Show a tqdm progress bar over epochs.
        device: Where the fit runs (``systems.learning.devices``); the policy and its
            snapshots come back on the CPU. Other devices give other rounding.

    Returns:
        :class:`TrainingResult`.

    Raises:
        ValueError: On wrong shapes, non-finite data, too few samples, or a model
            whose output does not match the targets.
        FloatingPointError: If the training loss or validation NLL becomes non-finite.
    """
    obs_np, tgt_np = _checked_data(observations, targets)
    config.validate()
    n_total = obs_np.shape[0]
    n_val = int(round(config.validation_fraction * n_total))
    n_train = n_total - n_val
    if n_val < 1 or n_train < 2:
        raise ValueError(f"need at least 2 training and 1 validation sample, got {n_total} samples")
    rng = np.random.default_rng(seed)
    perm = rng.permutation(n_total)
    train_idx, val_idx = perm[:n_train], perm[n_train:]
    model, scaling = _scaling(model, obs_np, tgt_np, train_idx, config)
    target = device if isinstance(device, torch.device) else resolve_device(device)
    with torch.random.fork_rng(devices=random_devices(target)):
        torch.manual_seed(seed)
        core = _build_core(model, config.length_scale**2 / n_train, 2.0 / n_train)
        trainer = Trainer(core.to(target), scaling, config, seed)
        trainer.set_data(obs_np, tgt_np, train_idx, val_idx)
        trainer.fit(progress)
    if trainer.best_state is not None:
        core.load_state_dict(trainer.best_state)
    core.eval()
    trainer.policy.eval().to("cpu")
    return TrainingResult(
        model=trainer.policy,
        history=trainer.history,
        best_epoch=trainer.best_epoch,
        epochs_run=trainer.epoch,
        stopped_early=trainer.stopped_early,
        dropout_probabilities=trainer.policy.dropout_probabilities(),
        val_nll=trainer.best_nll,
        num_train=n_train,
        num_val=n_val,
        train_indices=train_idx,
        val_indices=val_idx,
        snapshots={epoch: _on_cpu(state) for epoch, state in trainer.snapshots.items()},
    )


def _on_cpu(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {name: tensor.cpu() for name, tensor in state.items()}


def _checked_data(observations, targets) -> tuple[np.ndarray, np.ndarray]:
    """The training arrays (float32 images stay float32; the rest float64); raises on bad
    shapes or non-finite values."""
    obs_np = np.asarray(observations)
    if obs_np.dtype != np.float32:  # float32 (images) stays float32: it bounds the memory
        obs_np = obs_np.astype(np.float64)
    tgt_np = np.asarray(targets, dtype=np.float64)
    if obs_np.ndim < 2:
        raise ValueError(
            f"observations must have shape (num_samples, *obs_shape), got {obs_np.shape}"
        )
    if tgt_np.ndim != 2 or tgt_np.shape[0] != obs_np.shape[0]:
        raise ValueError(
            f"targets must have shape ({obs_np.shape[0]}, output_dim), got {tgt_np.shape}"
        )
    if not (np.isfinite(obs_np).all() and np.isfinite(tgt_np).all()):
        raise ValueError("observations and targets must be finite")
    return obs_np, tgt_np


def _scaling(model, obs_np: np.ndarray, tgt_np: np.ndarray, train_idx, config: TrainingConfig):
    """``(model or its core, (obs_mean, obs_std, target_mean, target_std))``: a policy being
    fine-tuned keeps its own scaling; otherwise the training split's statistics."""
    if isinstance(model, NormalizedPolicy):
        if tuple(model.input_shape) != tuple(obs_np.shape[1:]):
            raise ValueError(
                f"observations have shape {obs_np.shape[1:]} per sample, the policy to "
                f"fine-tune expects {tuple(model.input_shape)}"
            )
        buffers = (model.obs_mean, model.obs_std, model.target_mean, model.target_std)
        return model.core, tuple(b.detach().cpu().numpy().astype(np.float64) for b in buffers)
    obs_train = obs_np[train_idx]
    if config.observation_normalization == "global":
        obs_mean = np.full(obs_np.shape[1:], obs_train.mean(dtype=np.float64))
        obs_std = np.full(obs_np.shape[1:], float(_std_floor(obs_train.std(dtype=np.float64))))
    else:
        obs_mean = obs_train.mean(axis=0, dtype=np.float64)
        obs_std = _std_floor(obs_train.std(axis=0, dtype=np.float64))
    tgt_mean = tgt_np[train_idx].mean(axis=0)
    tgt_std = _std_floor(tgt_np[train_idx].std(axis=0))
    return model, (obs_mean, obs_std, tgt_mean, tgt_std)


class Trainer:
    """Adam on the heteroscedastic loss plus the dropout regularisers, in normalised units,
    with early stopping on the validation NLL in raw units (dropout off).

    Args:
        core: The network in normalised units (its regularisers already set).
        scaling: ``(obs_mean, obs_std, target_mean, target_std)`` of the wrapping policy.
        config: Training hyper-parameters.
        seed: Seed of the shuffling (the masks come from torch's global generator, which the
            caller seeds).
    """

    def __init__(self, core: nn.Module, scaling, config: TrainingConfig, seed: int) -> None:
        self.core, self.config, self.seed = core, config, seed
        param = next(core.parameters())
        self.device, self.dtype = param.device, param.dtype
        if config.memory_format == "channels_last":
            core.to(memory_format=torch.channels_last)  # only 4-D (convolution) weights change
        self.policy = NormalizedPolicy(core, *scaling).to(self.device)
        self.scaling = scaling
        self.history = TrainingHistory()
        self.best_nll = math.inf
        self.best_state: dict[str, torch.Tensor] | None = None
        self.snapshots: dict[int, dict[str, torch.Tensor]] = {}
        self.best_epoch = 0
        self.stopped_early = False
        self.epoch = 0

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        tensor = torch.as_tensor(array, dtype=self.dtype, device=self.device)
        if tensor.ndim == 4 and self.config.memory_format == "channels_last":
            return tensor.contiguous(memory_format=torch.channels_last)
        return tensor

    def set_data(self, obs_np, tgt_np, train_idx, val_idx) -> None:
        """Normalised training tensors and raw validation tensors; checks the output shape."""
        obs_mean, obs_std, tgt_mean, tgt_std = self.scaling
        obs_train = obs_np[train_idx]
        kind = obs_np.dtype
        self.x_train = self._tensor((obs_train - obs_mean.astype(kind)) / obs_std.astype(kind))
        del obs_train
        self.y_train = self._tensor((tgt_np[train_idx] - tgt_mean) / tgt_std)
        self.x_val = self._tensor(obs_np[val_idx])
        self.y_val = self._tensor(tgt_np[val_idx])
        with torch.no_grad():
            probe_mean, probe_log_var = self.core(self.x_train[:1])
        if (
            tuple(probe_mean.shape) != (1, tgt_np.shape[1])
            or probe_log_var.shape != probe_mean.shape
        ):
            raise ValueError(
                f"model outputs mean of shape {tuple(probe_mean.shape[1:])} per sample, "
                f"targets have shape ({tgt_np.shape[1]},)"
            )

    def make_optimizer(self):
        """Adam (multi-tensor) and the configured learning-rate schedule (or None)."""
        config = self.config
        # The multi-tensor ("foreach") step: the same arithmetic per parameter as the per-tensor
        # loop (bit-identical weights, checked over a training run), in fewer tensor operations.
        optimizer = torch.optim.Adam(self.core.parameters(), lr=config.learning_rate, foreach=True)
        total_steps = config.max_epochs * -(-self.x_train.shape[0] // config.batch_size)
        scheduler = None
        if config.learning_rate_schedule == "cosine":
            scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=total_steps)
        elif config.learning_rate_schedule == "one_cycle":
            scheduler = torch.optim.lr_scheduler.OneCycleLR(
                optimizer, max_lr=config.learning_rate, total_steps=total_steps
            )
        return optimizer, scheduler

    def loss(self, mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor):
        """The configured heteroscedastic loss (faithful, beta-NLL or the plain one)."""
        if self.config.loss == "faithful":
            return faithful_heteroscedastic_loss(mean, log_var, target)
        if self.config.nll_beta > 0:
            return beta_heteroscedastic_loss(mean, log_var, target, self.config.nll_beta)
        return heteroscedastic_loss(mean, log_var, target)

    def fit(self, progress: bool) -> None:
        """Epochs until ``max_epochs`` or ``patience`` epochs without a better validation NLL."""
        config = self.config
        generator = torch.Generator(device="cpu").manual_seed(self.seed)
        optimizer, scheduler = self.make_optimizer()
        self.core.train()
        set_dropout_sampling(self.core, True)
        bar = tqdm(range(1, config.max_epochs + 1), disable=not progress, desc="train policy")
        for epoch in bar:
            self.epoch = epoch
            order = torch.randperm(self.x_train.shape[0], generator=generator).to(self.device)
            loss, nll = self.run_epoch(order, optimizer, scheduler)
            self._record(epoch, loss, nll, optimizer)
            bar.set_postfix(val_nll=f"{self.history.val_nll[-1]:.4f}", best=self.best_epoch)
            if epoch - self.best_epoch >= config.patience:
                self.stopped_early = epoch < config.max_epochs
                break
        bar.close()

    def run_epoch(self, order, optimizer, scheduler) -> tuple[float, float]:
        """One pass over the shuffled training set; the mean loss and NLL per batch."""
        loss_sum = nll_sum = 0.0
        batches = 0
        core, size = self.core, self.config.batch_size
        for start in range(0, self.x_train.shape[0], size):
            idx = order[start : start + size]
            mean, log_var = core(self.x_train[idx])
            nll = self.loss(mean, log_var, self.y_train[idx])
            loss = nll + total_regularization(core).to(nll.device)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite training loss at epoch {self.epoch}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if scheduler is not None:
                scheduler.step()
            loss_sum += float(loss.detach())
            nll_sum += float(nll.detach())
            batches += 1
        return loss_sum / batches, nll_sum / batches

    def _record(self, epoch: int, loss: float, nll: float, optimizer) -> None:
        """Validation NLL, history, snapshots and the best weights after an epoch."""
        val_nll = _evaluate_nll(self.policy, self.x_val, self.y_val, self.config.eval_batch_size)
        if not math.isfinite(val_nll):
            raise FloatingPointError(f"non-finite validation NLL at epoch {epoch}")
        core, history = self.core, self.history
        set_dropout_sampling(core, True)
        history.epoch.append(epoch)
        history.train_loss.append(loss)
        history.train_nll.append(nll)
        history.val_nll.append(val_nll)
        history.dropout_probabilities.append(
            [layer.dropout_probability for layer in concrete_dropout_layers(core)]
        )
        history.learning_rate.append(float(optimizer.param_groups[0]["lr"]))
        if self.config.snapshot_interval and epoch % self.config.snapshot_interval == 0:
            self.snapshots[epoch] = {k: v.detach().clone() for k, v in core.state_dict().items()}
        if val_nll < self.best_nll:
            self.best_nll, self.best_epoch = val_nll, epoch
            self.best_state = {k: v.detach().clone() for k, v in core.state_dict().items()}
