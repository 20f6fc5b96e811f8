"""Tests for systems.learning: concrete dropout, heteroscedastic loss, MC prediction,
training and checkpointing. All tests are seeded and use real torch computations."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch
from torch import nn

from systems.learning import (
    BayesianMLP,
    BayesianMLPConfig,
    CheckpointError,
    ConcreteDropout,
    MCPrediction,
    MonteCarloDropout,
    NormalizedPolicy,
    SpatialConcreteDropout,
    TrainingConfig,
    concrete_dropout_layers,
    dropout_sampling,
    gaussian_nll,
    heteroscedastic_loss,
    load_checkpoint,
    mc_predict,
    mc_predict_sequential,
    save_checkpoint,
    set_dropout_sampling,
    train_bayesian_policy,
)


@pytest.fixture(autouse=True)
def _single_thread_and_seed() -> None:
    torch.set_num_threads(1)
    torch.manual_seed(1234)


def _set_p(layer: ConcreteDropout, p: float) -> None:
    with torch.no_grad():
        layer.p_logit.fill_(math.log(p) - math.log1p(-p))


def _sigmoid(v: float) -> float:
    return 1.0 / (1.0 + math.exp(-v))


def _expected_relaxed_mask_mean(p: float, temperature: float, n: int = 2_000_000) -> float:
    """E[(1 - z) / (1 - p)] by midpoint quadrature over u ~ U(0, 1) (float64)."""
    eps = 1e-7
    u = (np.arange(n) + 0.5) / n
    logit = (
        math.log(p + eps) - math.log(1 - p + eps) + np.log(u + eps) - np.log(1 - u + eps)
    ) / temperature
    z = 1.0 / (1.0 + np.exp(-logit))
    return float(np.mean((1.0 - z) / (1.0 - p)))


# ---------------------------------------------------------------- concrete dropout


def test_init_probability_default_and_configurable() -> None:
    layer = ConcreteDropout(nn.Linear(3, 2))
    assert layer.dropout_probability == pytest.approx(0.1, abs=1e-6)
    assert layer.sample is True
    assert isinstance(layer.p_logit, nn.Parameter)
    assert ConcreteDropout(nn.Linear(3, 2), init_p=0.25).dropout_probability == pytest.approx(
        0.25, abs=1e-6
    )
    with pytest.raises(ValueError, match="init_p"):
        ConcreteDropout(nn.Linear(3, 2), init_p=1.0)


def test_dense_mask_statistics() -> None:
    p = 0.3
    layer = ConcreteDropout(nn.Identity(), in_features=50)
    _set_p(layer, p)
    x = torch.ones(20_000, 50)
    with torch.no_grad():
        y = layer(x)
    n = y.numel()
    # Dropped <=> z > 0.5 <=> y < 0.5 / (1 - p); P(z > 0.5) = p exactly.
    dropped = (y < 0.5 / (1 - p)).double().mean().item()
    assert abs(dropped - p) < 5 * math.sqrt(p * (1 - p) / n)
    # Temperature 0.1: P(0.1 < z < 0.9) = P(|logit p + L| < 0.1 log 9), L ~ Logistic(0, 1).
    mid = ((y > 0.1 / (1 - p)) & (y < 0.9 / (1 - p))).double().mean().item()
    a = math.log(p / (1 - p))
    expected_mid = _sigmoid(0.1 * math.log(9) + a) - _sigmoid(-0.1 * math.log(9) + a)
    assert abs(mid - expected_mid) < 5 * math.sqrt(expected_mid * (1 - expected_mid) / n)
    # Mean of the rescaled output ~ input (exact relaxed expectation ~0.9985).
    expected = _expected_relaxed_mask_mean(p, 0.1)
    assert abs(expected - 1.0) < 0.003
    std = y.std().item()
    assert abs(y.mean().item() - expected) < 5 * std / math.sqrt(n)
    # Independent elements: the mask differs across features of one sample.
    assert (y[:, 0] != y[:, 1]).any()


def test_spatial_mask_constant_over_hw_and_statistics() -> None:
    p = 0.3
    conv = nn.Conv2d(8, 4, kernel_size=1, bias=False)
    layer = SpatialConcreteDropout(conv)
    assert layer.temperature == pytest.approx(2 / 3)
    assert layer.in_features == 8
    _set_p(layer, p)
    x = torch.ones(4000, 8, 5, 6)
    with torch.no_grad():
        mask = layer.sample_mask(x)
    assert mask.shape == (4000, 8, 1, 1)
    masked = x * mask
    assert torch.equal(masked, masked[:, :, :1, :1].expand_as(masked))
    m = mask.flatten()
    n = m.numel()
    dropped = (m < 0.5 / (1 - p)).double().mean().item()
    assert abs(dropped - p) < 5 * math.sqrt(p * (1 - p) / n)
    expected = _expected_relaxed_mask_mean(p, 2 / 3)
    assert abs(m.mean().item() - expected) < 5 * m.std().item() / math.sqrt(n)
    # Forward path: masks applied to the conv input, per (sample, channel).
    ident = SpatialConcreteDropout(nn.Identity(), in_features=8)
    with torch.no_grad():
        out = ident(torch.ones(16, 8, 3, 3))
    assert torch.equal(out, out[:, :, :1, :1].expand_as(out))
    assert not torch.equal(out[0], out[1])
    with pytest.raises(ValueError, match="channels"):
        ident(torch.ones(4, 8))


def test_sampling_flag_controls_masks_regardless_of_train_eval() -> None:
    layer = ConcreteDropout(nn.Identity(), in_features=10)
    _set_p(layer, 0.5)
    x = torch.randn(64, 10)
    layer.eval()
    with torch.no_grad():
        assert not torch.allclose(layer(x), x)  # MC dropout on in eval mode
        layer.sample = False
        assert torch.equal(layer(x), x)  # deterministic: no mask in train mode either
        layer.train()
        assert torch.equal(layer(x), x)
    model = BayesianMLP(3, 2, hidden_sizes=(8,))
    with dropout_sampling(model, False):
        assert all(not m.sample for m in concrete_dropout_layers(model))
    assert all(m.sample for m in concrete_dropout_layers(model))
    set_dropout_sampling(model, False)
    assert all(not m.sample for m in concrete_dropout_layers(model))


def _neg_entropy(p: torch.Tensor) -> torch.Tensor:
    return p * torch.log(p) + (1 - p) * torch.log(1 - p)


def test_dense_regularizer_matches_formula_including_bias() -> None:
    lin = nn.Linear(7, 3)
    wr, dr = 3e-3, 2e-2
    layer = ConcreteDropout(lin, weight_regularizer=wr, dropout_regularizer=dr, init_p=0.2)
    _set_p(layer, 0.37)
    p = torch.sigmoid(layer.p_logit.detach())
    sum_sq = lin.weight.detach().pow(2).sum() + lin.bias.detach().pow(2).sum()
    expected = wr * sum_sq / (1 - p) + dr * 7 * _neg_entropy(p)
    got = layer.regularization()
    assert got.ndim == 0
    assert got.item() == pytest.approx(expected.item(), rel=1e-5)
    # The weight term covers the bias: changing only the bias changes it as the formula says.
    with torch.no_grad():
        lin.bias.add_(1.0)
    delta_sq = lin.bias.detach().pow(2).sum() - (lin.bias.detach() - 1.0).pow(2).sum()
    assert (layer.regularization() - got).item() == pytest.approx(
        (wr * delta_sq / (1 - p)).item(), rel=1e-4
    )


def test_spatial_regularizer_uses_channel_count() -> None:
    conv = nn.Conv2d(5, 4, kernel_size=3)
    wr, dr = 1e-3, 1e-2
    layer = SpatialConcreteDropout(conv, weight_regularizer=wr, dropout_regularizer=dr)
    _set_p(layer, 0.2)
    p = torch.sigmoid(layer.p_logit.detach())
    sum_sq = conv.weight.detach().pow(2).sum() + conv.bias.detach().pow(2).sum()
    expected = wr * sum_sq / (1 - p) + dr * 5 * _neg_entropy(p)  # K = 5 channels, not 5*H*W
    assert layer.regularization().item() == pytest.approx(expected.item(), rel=1e-5)


def test_p_logit_gets_gradient_and_moves() -> None:
    torch.manual_seed(0)
    x = torch.randn(256, 4)
    y = x @ torch.tensor([[1.0], [-2.0], [0.5], [0.0]])
    model = BayesianMLP(4, 1, hidden_sizes=(32,), weight_regularizer=1e-4, dropout_regularizer=1e-2)
    layers = concrete_dropout_layers(model)
    opt = torch.optim.Adam(model.parameters(), lr=3e-2)
    for _ in range(40):
        mean, log_var = model(x)
        loss = heteroscedastic_loss(mean, log_var, y) + model.regularization()
        opt.zero_grad()
        loss.backward()
        assert all(layer.p_logit.grad is not None for layer in layers)
        assert all(layer.p_logit.grad.abs().item() > 0 for layer in layers)
        opt.step()
    # Observed: input layer p ~0.04, output layer p ~0.09 after 40 steps.
    moves = [abs(p - 0.1) for p in model.dropout_probabilities()]
    assert min(moves) > 1e-3 and max(moves) > 0.02


# ---------------------------------------------------------------- model and loss


def test_bayesian_mlp_structure_and_shapes() -> None:
    model = BayesianMLP(4, 2, hidden_sizes=(16, 8))
    layers = concrete_dropout_layers(model)
    assert len(layers) == 3  # in front of every weight layer, incl. input and output
    assert [layer.layer.in_features for layer in layers] == [4, 16, 8]
    assert layers[-1].layer.out_features == 4  # mean + log_var
    mean, log_var = model(torch.randn(5, 4))
    assert mean.shape == (5, 2) and log_var.shape == (5, 2)
    set_dropout_sampling(model, False)
    with torch.no_grad():
        out = layers[-1](model.activation(layers[1](model.activation(layers[0](torch.ones(1, 4))))))
        mean, log_var = model(torch.ones(1, 4))
    assert torch.equal(mean, out[:, :2]) and torch.equal(log_var, out[:, 2:])
    reg = model.regularization()
    assert reg.item() == pytest.approx(sum(layer.regularization().item() for layer in layers))
    assert model.dropout_probabilities() == pytest.approx([0.1, 0.1, 0.1], abs=1e-6)
    with pytest.raises(ValueError, match=r"\(batch, 4\)"):
        model(torch.randn(5, 3))


def test_every_dropout_layer_is_used_in_forward() -> None:
    model = BayesianMLP(4, 2, hidden_sizes=(16, 8), init_dropout_p=0.3)
    x = torch.randn(32, 4)
    for i, layer in enumerate(concrete_dropout_layers(model)):
        set_dropout_sampling(model, False)
        layer.sample = True  # only layer i samples
        with torch.no_grad():
            a, b = model(x), model(x)
        assert not torch.equal(a[0], b[0]), f"dropout layer {i} has no effect"
        assert not torch.equal(a[1], b[1]), f"dropout layer {i} has no effect"


def test_config_round_trip() -> None:
    cfg = BayesianMLPConfig(3, 1, hidden_sizes=(10, 20), activation="tanh", init_dropout_p=0.2)
    data = cfg.to_dict()
    assert data["hidden_sizes"] == [10, 20]
    assert BayesianMLPConfig.from_dict(data) == cfg
    with pytest.raises(ValueError, match="unknown"):
        BayesianMLPConfig.from_dict({**data, "bogus": 1})
    with pytest.raises(ValueError, match="activation"):
        BayesianMLPConfig(3, 1, activation="nope")
    assert BayesianMLP(config=cfg).dropout_probabilities() == pytest.approx([0.2] * 3, abs=1e-6)


def test_heteroscedastic_loss_matches_formula() -> None:
    gen = torch.Generator().manual_seed(3)
    mean = torch.randn(6, 3, generator=gen, dtype=torch.float64)
    log_var = torch.randn(6, 3, generator=gen, dtype=torch.float64)
    target = torch.randn(6, 3, generator=gen, dtype=torch.float64)
    m, s, y = mean.numpy(), log_var.numpy(), target.numpy()
    expected = np.mean(np.sum(np.exp(-s) * (y - m) ** 2 + s, axis=1))
    assert heteroscedastic_loss(mean, log_var, target).item() == pytest.approx(expected, rel=1e-12)
    nll = gaussian_nll(mean, log_var, target).item()
    assert 2 * nll - 3 * math.log(2 * math.pi) == pytest.approx(expected, rel=1e-12)


def test_beta_nll_interpolates_between_the_paper_loss_and_squared_error() -> None:
    from systems.learning import TrainingConfig, beta_heteroscedastic_loss

    gen = torch.Generator().manual_seed(4)
    target = torch.randn(8, 2, generator=gen, dtype=torch.float64)
    log_var = torch.randn(8, 2, generator=gen, dtype=torch.float64)
    mean = torch.randn(8, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    plain = heteroscedastic_loss(mean, log_var, target)
    assert beta_heteroscedastic_loss(mean, log_var, target, 0.0).item() == pytest.approx(
        plain.item(), rel=1e-12
    )
    # beta = 1: the mean's gradient is the squared error's, whatever variance is predicted.
    (gradient,) = torch.autograd.grad(beta_heteroscedastic_loss(mean, log_var, target, 1.0), mean)
    squared = ((target - mean) ** 2).sum(dim=1).mean()
    (expected,) = torch.autograd.grad(squared, mean)
    torch.testing.assert_close(gradient, expected)
    with pytest.raises(ValueError, match="beta"):
        beta_heteroscedastic_loss(mean, log_var, target, 1.5)
    with pytest.raises(ValueError, match="nll_beta"):
        TrainingConfig(nll_beta=-0.1).validate()


def test_faithful_loss_gives_the_mean_a_squared_error_and_the_variance_the_nll() -> None:
    from systems.learning import TrainingConfig, faithful_heteroscedastic_loss

    gen = torch.Generator().manual_seed(5)
    target = torch.randn(8, 2, generator=gen, dtype=torch.float64)
    log_var = torch.randn(8, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    mean = torch.randn(8, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    loss = faithful_heteroscedastic_loss(mean, log_var, target)
    squared = ((target - mean) ** 2).sum(dim=1).mean()
    plain = heteroscedastic_loss(mean, log_var, target)
    assert loss.item() == pytest.approx(squared.item() + plain.item(), rel=1e-12)
    mean_gradient, log_var_gradient = torch.autograd.grad(loss, (mean, log_var))
    torch.testing.assert_close(mean_gradient, torch.autograd.grad(squared, mean)[0])
    (expected_log_var_gradient,) = torch.autograd.grad(plain, log_var)
    torch.testing.assert_close(log_var_gradient, expected_log_var_gradient)
    with pytest.raises(ValueError, match="loss"):
        TrainingConfig(loss="mse")
    with pytest.raises(ValueError, match="nll_beta must be 0 with loss 'faithful'"):
        TrainingConfig(loss="faithful", nll_beta=0.5)


def test_one_cycle_schedule_warms_up_then_anneals() -> None:
    x, y, _ = _hetero_data(300, seed=1)
    config = TrainingConfig(
        max_epochs=6,
        patience=6,
        batch_size=64,
        learning_rate=2e-3,
        learning_rate_schedule="one_cycle",
        loss="faithful",
    )
    result = train_bayesian_policy(
        BayesianMLPConfig(1, 1, hidden_sizes=(8,)), x, y, config, 3, False
    )
    rates = result.history.learning_rate
    peak = int(np.argmax(rates))
    assert 0 < peak < len(rates) - 1  # up to learning_rate after 30 % of the steps, then down
    assert max(rates) <= 2e-3 + 1e-12 and rates[-1] < rates[0] < max(rates)
    assert np.isfinite(result.val_nll) and result.epochs_run == 6
    # The trainer used the faithful loss: its data term is the heteroscedastic loss plus the
    # squared error, so it exceeds the same run's fit under the paper's loss by a margin.
    paper = train_bayesian_policy(
        BayesianMLPConfig(1, 1, hidden_sizes=(8,)),
        x,
        y,
        TrainingConfig(
            max_epochs=6,
            patience=6,
            batch_size=64,
            learning_rate=2e-3,
            learning_rate_schedule="one_cycle",
        ),
        3,
        False,
    )
    assert result.history.train_nll[-1] > paper.history.train_nll[-1] + 0.1


@pytest.mark.parametrize(
    ("mean_shape", "log_var_shape", "target_shape", "name"),
    [
        ((6,), (6,), (6,), "mean"),
        ((6, 3), (6, 2), (6, 3), "log_var"),
        ((6, 3), (6, 3), (6,), "target"),
        ((6, 3), (6, 3), (5, 3), "target"),
    ],
)
def test_heteroscedastic_loss_shape_errors(
    mean_shape: tuple[int, ...],
    log_var_shape: tuple[int, ...],
    target_shape: tuple[int, ...],
    name: str,
) -> None:
    with pytest.raises(ValueError, match=rf"^{name} must have shape"):
        heteroscedastic_loss(
            torch.zeros(mean_shape), torch.zeros(log_var_shape), torch.zeros(target_shape)
        )


# ---------------------------------------------------------------- MC prediction


def test_mc_predict_shapes_and_total() -> None:
    model = BayesianMLP(3, 2, hidden_sizes=(16,))
    pred = mc_predict(model, torch.randn(7, 3), num_samples=20)
    assert isinstance(pred, MCPrediction)
    for t in (pred.mean, pred.epistemic, pred.aleatoric, pred.total):
        assert t.shape == (7, 2)
    assert torch.allclose(pred.total, pred.epistemic + pred.aleatoric)
    assert (pred.epistemic > 0).all()
    assert (pred.aleatoric > 0).all()
    single = mc_predict(model, np.zeros((2, 3)), num_samples=1)
    assert torch.equal(single.epistemic, torch.zeros(2, 2))  # ddof 0 population variance


def test_mc_predict_validation_and_state_restored() -> None:
    model = BayesianMLP(3, 2, hidden_sizes=(8,))
    for bad in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match="num_samples"):
            mc_predict(model, torch.zeros(2, 3), bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"\(batch, 3\)"):
        mc_predict(model, torch.zeros(2, 4), 5)
    with pytest.raises(ValueError, match=r"\(batch, 3\)"):
        mc_predict_sequential(model, torch.zeros(3), 5)
    set_dropout_sampling(model, False)
    model.train()
    pred = mc_predict(model, torch.randn(4, 3), 50)
    assert (pred.epistemic > 0).all()  # sampling forced on inside
    assert all(not m.sample for m in concrete_dropout_layers(model))  # flags restored
    assert model.training  # train/eval mode restored


def test_mc_epistemic_zero_without_sampling_and_tiny_p() -> None:
    model = BayesianMLP(3, 2, hidden_sizes=(16, 16))
    x = torch.randn(8, 3)
    set_dropout_sampling(model, False)
    off = mc_predict(model, x, 30, force_sampling=False)
    assert off.epistemic.abs().max().item() < 1e-10
    ref_mean, ref_log_var = model(x)
    assert torch.allclose(off.mean, ref_mean.detach(), atol=1e-6)
    assert torch.allclose(off.aleatoric, ref_log_var.detach().exp(), rtol=1e-5)
    tiny = BayesianMLP(3, 2, hidden_sizes=(16, 16), init_dropout_p=1e-9)
    pred = mc_predict(tiny, x, 30)
    assert pred.epistemic.max().item() < 1e-6 * pred.aleatoric.min().item()
    normal = mc_predict(BayesianMLP(3, 2, hidden_sizes=(16, 16), init_dropout_p=0.2), x, 30)
    assert (normal.epistemic > 1e-4).all()


def test_mc_predict_moments_exact_given_same_noise() -> None:
    model = BayesianMLP(2, 2, hidden_sizes=(16,), init_dropout_p=0.3)
    x = torch.tensor([[-2.0, 1.0], [0.5, 0.5], [3.0, -1.0]])
    k = 50
    torch.manual_seed(11)
    pred = mc_predict(model, x, k)
    torch.manual_seed(11)  # same masks: one forward pass over the sample-major repeat
    with torch.no_grad():
        mean, log_var = model(x.repeat(k, 1))
    means = mean.reshape(k, 3, 2).numpy().astype(np.float64)
    variances = np.exp(log_var.reshape(k, 3, 2).numpy().astype(np.float64))
    np.testing.assert_allclose(pred.mean.numpy(), means.mean(axis=0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(pred.epistemic.numpy(), means.var(axis=0, ddof=0), rtol=1e-4)
    np.testing.assert_allclose(pred.aleatoric.numpy(), variances.mean(axis=0), rtol=1e-5)
    np.testing.assert_allclose(
        pred.total.numpy(), means.var(axis=0) + variances.mean(axis=0), rtol=1e-4
    )


def _reference_predict(model: nn.Module, x: torch.Tensor, k: int, seed: int) -> torch.Tensor:
    """The MC moments from a freshly built copy of ``model`` (no cached rates)."""
    fresh = BayesianMLP(2, 2, hidden_sizes=(16,))
    fresh.load_state_dict(model.state_dict())
    torch.manual_seed(seed)
    return MonteCarloDropout(fresh, fused=False)(x, k).total


def test_a_bound_predictor_reads_the_model_live_and_matches_mc_predict() -> None:
    model = BayesianMLP(2, 2, hidden_sizes=(16,), init_dropout_p=0.3)
    x = torch.tensor([[-2.0, 1.0], [0.5, 0.5]])
    bound = MonteCarloDropout(model)
    for _ in range(2):  # the second call uses the layers' cached rates
        torch.manual_seed(5)
        expected = MonteCarloDropout(model, fused=False)(x, 20).total
        torch.manual_seed(5)
        assert torch.equal(bound(x, 20).total, expected)
    for layer in concrete_dropout_layers(model):  # an optimiser step moves p in place
        with torch.no_grad():
            layer.p_logit.add_(1.5)
            layer.layer.weight.mul_(0.5)
    torch.manual_seed(5)
    assert torch.equal(bound(x, 20).total, _reference_predict(model, x, 20, 5))
    for layer in concrete_dropout_layers(model):  # a conversion replaces the storage
        layer.p_logit.data = layer.p_logit.data - 2.0
    torch.manual_seed(5)
    assert torch.equal(bound(x, 20).total, _reference_predict(model, x, 20, 5))
    model(x)[0].sum().backward()  # a training pass after inference has its gradient
    assert all(layer.p_logit.grad is not None for layer in concrete_dropout_layers(model))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_fused_mlp_pass_equals_the_layer_by_layer_pass_bit_for_bit(dtype) -> None:
    core = BayesianMLP(5, 1, hidden_sizes=(64, 32), init_dropout_p=0.2).to(dtype)
    with torch.no_grad():
        for index, layer in enumerate(concrete_dropout_layers(core)):
            layer.p_logit.fill_(-2.0 + index)  # a different rate per layer
    stats = (torch.randn(5), torch.rand(5) + 0.5, torch.tensor([0.3]), torch.tensor([2.0]))
    policy = NormalizedPolicy(core, *stats).to(dtype)
    generator = torch.Generator().manual_seed(0)
    for model in (policy, core):
        fused, layered = MonteCarloDropout(model), MonteCarloDropout(model, fused=False)
        assert fused._fused is not None and layered._fused is None
        for batch, k in ((1, 50), (3, 7), (2, 1)):
            x = torch.randn(batch, 5, generator=generator, dtype=dtype) * 3.0
            torch.manual_seed(batch + k)
            expected, after_layered = layered(x, k), torch.get_rng_state()
            torch.manual_seed(batch + k)
            got, after_fused = fused(x, k), torch.get_rng_state()
            for name in ("mean", "epistemic", "aleatoric", "total"):
                assert torch.equal(getattr(got, name), getattr(expected, name)), name
            assert torch.equal(after_fused, after_layered)  # the same draws were consumed


def test_models_other_than_a_plain_bayesian_mlp_keep_the_layer_by_layer_pass() -> None:
    class Subclassed(BayesianMLP):
        def forward(self, x):
            mean, log_var = super().forward(x)
            return 2.0 * mean, log_var

    assert MonteCarloDropout(Subclassed(2, 1, hidden_sizes=(8,)))._fused is None
    assert (
        MonteCarloDropout(BayesianMLP(2, 1, hidden_sizes=(8,)), force_sampling=False)._fused is None
    )


def test_mc_batched_matches_sequential_statistically() -> None:
    torch.manual_seed(5)
    model = BayesianMLP(2, 2, hidden_sizes=(32, 32), init_dropout_p=0.2)
    with torch.no_grad():
        model.output.layer.bias[2:] = torch.tensor([-1.0, 0.5])  # distinct aleatoric scales
    # Very different inputs so that a wrong (K, B) reshape would mix them up.
    x = torch.tensor([[-3.0, 2.0], [0.0, 0.0], [2.5, -1.0], [4.0, 4.0]])
    k = 4000
    batched = mc_predict(model, x, k)
    sequential = mc_predict_sequential(model, x, k)
    assert batched.mean.shape == sequential.mean.shape == (4, 2)
    se_mean = torch.sqrt((batched.epistemic + sequential.epistemic) / k)
    assert ((batched.mean - sequential.mean).abs() <= 5 * se_mean + 1e-6).all()
    rel_epi = (batched.epistemic - sequential.epistemic).abs() / sequential.epistemic
    assert rel_epi.max().item() < 0.2
    rel_alea = (batched.aleatoric - sequential.aleatoric).abs() / sequential.aleatoric
    assert rel_alea.max().item() < 0.1
    # Sanity: inputs are distinguishable, so the check above is meaningful.
    spread = (batched.mean[:, None, :] - batched.mean[None, :, :]).abs().amax()
    assert spread > 20 * se_mean.max()


class _TinyConvNet(nn.Module):
    """Conv net with spatial concrete dropout returning (mean, log_var)."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = SpatialConcreteDropout(nn.Conv2d(3, 4, kernel_size=3, padding=1), init_p=0.2)
        self.head = ConcreteDropout(nn.Linear(4, 2))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = torch.relu(self.conv(x)).mean(dim=(2, 3))
        out = self.head(h)
        return out[:, :1], out[:, 1:]


def test_mc_predict_works_for_conv_models() -> None:
    model = _TinyConvNet()
    x = torch.randn(5, 3, 6, 6)
    batched = mc_predict(model, x, 3000)
    sequential = mc_predict_sequential(model, x, 3000)
    assert batched.mean.shape == (5, 1)
    assert (batched.epistemic > 0).all()
    se = torch.sqrt((batched.epistemic + sequential.epistemic) / 3000)
    assert ((batched.mean - sequential.mean).abs() <= 5 * se + 1e-6).all()
    rel = (batched.epistemic - sequential.epistemic).abs() / sequential.epistemic
    assert rel.max().item() < 0.25


# ---------------------------------------------------------------- training


def _hetero_data(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, size=(n, 1))
    sigma = 0.05 + 0.25 * (x + 1.0) / 2.0  # noise std grows from 0.05 to 0.30 with x
    y = np.sin(3.0 * x) + sigma * rng.standard_normal((n, 1))
    return x, y, sigma


@pytest.fixture(scope="module")
def trained() -> tuple:
    torch.set_num_threads(1)
    x, y, sigma = _hetero_data(2000, seed=0)
    config = TrainingConfig(max_epochs=300, patience=20, batch_size=128, learning_rate=3e-3)
    result = train_bayesian_policy(
        BayesianMLPConfig(1, 1, hidden_sizes=(64, 64)), x, y, config, seed=0, progress=False
    )
    return result, x, y, sigma, config


def test_training_reaches_good_validation_nll(trained: tuple) -> None:
    result, x, y, sigma, _ = trained
    val = result.val_indices
    assert result.num_train == 1600 and result.num_val == 400
    assert len(set(val) & set(result.train_indices)) == 0
    resid = y[val] - np.sin(3 * x[val])
    oracle = np.mean(0.5 * np.log(2 * np.pi * sigma[val] ** 2) + resid**2 / (2 * sigma[val] ** 2))
    # Bounds calibrated over data/training seeds 0-9: val - oracle was 0.03-0.12 nats,
    # val NLL -0.25 to -0.41 (oracle ~ -0.43 here, a constant-variance fit ~ -0.25).
    assert result.val_nll < -0.2
    assert result.val_nll < oracle + 0.2
    assert result.val_nll > oracle - 0.1  # cannot beat the true noise model by much
    # Reported NLL is the raw-unit Gaussian NLL of the returned model, dropout off.
    xv = torch.as_tensor(x[val], dtype=torch.float32)
    yv = torch.as_tensor(y[val], dtype=torch.float32)
    with dropout_sampling(result.model, False), torch.no_grad():
        mean, log_var = result.model(xv)
        assert gaussian_nll(mean, log_var, yv).item() == pytest.approx(result.val_nll, abs=1e-4)
    # The learned variances beat the best constant variance around the same mean
    # (by 0.09-0.19 nats over seeds 0-9).
    mse = np.mean((y[val] - mean.numpy()) ** 2)
    constant_variance_nll = 0.5 * np.log(2 * np.pi * mse) + 0.5
    assert result.val_nll < constant_variance_nll - 0.04


def test_training_learns_heteroscedastic_noise(trained: tuple) -> None:
    result, *_ = trained
    model = result.model
    xs = torch.tensor([[-0.9], [-0.6], [-0.2], [0.2], [0.6], [0.9]])
    with dropout_sampling(model, False), torch.no_grad():
        mean, log_var = model(xs)
    std = torch.exp(0.5 * log_var).ravel()
    true_std = 0.05 + 0.25 * (xs.ravel() + 1) / 2
    assert std[5] > 2.0 * std[0]
    assert std[4] > std[1]
    assert torch.allclose(std, true_std, rtol=0.6)
    # Interior mean error was <= 0.06 over seeds 0-9.
    assert torch.allclose(mean.ravel()[1:5], torch.sin(3 * xs.ravel()[1:5]), atol=0.1)
    pred = mc_predict(model, xs, 100)
    assert pred.aleatoric[5, 0] > 2.0 * pred.aleatoric[0, 0]


def test_training_history_early_stopping_and_dropout(trained: tuple) -> None:
    result, _, _, _, config = trained
    h = result.history
    n = result.epochs_run
    assert h.epoch == list(range(1, n + 1))
    assert len(h.train_loss) == len(h.val_nll) == len(h.train_nll) == n
    assert all(len(ps) == 3 for ps in h.dropout_probabilities)
    assert all(math.isfinite(v) for v in h.train_loss + h.val_nll)
    assert h.train_loss[-1] < h.train_loss[0]
    assert result.stopped_early
    assert result.best_epoch < n < config.max_epochs
    assert n == result.best_epoch + config.patience
    assert result.val_nll == pytest.approx(min(h.val_nll))
    assert result.val_nll == pytest.approx(h.val_nll[result.best_epoch - 1])
    assert result.dropout_probabilities == pytest.approx(
        h.dropout_probabilities[result.best_epoch - 1]
    )
    assert all(abs(p - 0.1) > 0.01 for p in result.dropout_probabilities)
    # Regularisers scaled by the training-set size N = 1600.
    for layer in concrete_dropout_layers(result.model):
        assert layer.weight_regularizer == pytest.approx(config.length_scale**2 / 1600)
        assert layer.dropout_regularizer == pytest.approx(2 / 1600)
    assert result.model.core.config.dropout_regularizer == pytest.approx(2 / 1600)
    # Normalisation buffers are the training-split statistics.
    tr = result.train_indices
    x, y = _hetero_data(2000, seed=0)[:2]
    assert result.model.obs_mean.numpy() == pytest.approx(x[tr].mean(axis=0), abs=1e-6)
    assert result.model.target_std.numpy() == pytest.approx(y[tr].std(axis=0), abs=1e-6)


def test_training_is_seeded_and_validates_inputs() -> None:
    x, y, _ = _hetero_data(300, seed=1)
    cfg = TrainingConfig(max_epochs=2, batch_size=64)
    state = torch.random.get_rng_state()
    a = train_bayesian_policy(BayesianMLPConfig(1, 1, hidden_sizes=(8,)), x, y, cfg, 7, False)
    assert torch.equal(torch.random.get_rng_state(), state)  # caller's RNG untouched
    b = train_bayesian_policy(BayesianMLPConfig(1, 1, hidden_sizes=(8,)), x, y, cfg, 7, False)
    c = train_bayesian_policy(BayesianMLPConfig(1, 1, hidden_sizes=(8,)), x, y, cfg, 8, False)
    assert a.history.train_loss == b.history.train_loss
    assert a.history.train_loss != c.history.train_loss
    with pytest.raises(ValueError, match="observations"):
        train_bayesian_policy(BayesianMLPConfig(1, 1), x[:, 0], y, cfg, 0, False)
    with pytest.raises(ValueError, match="targets"):
        train_bayesian_policy(BayesianMLPConfig(1, 1), x, y[:-1], cfg, 0, False)
    with pytest.raises(ValueError, match="targets"):
        train_bayesian_policy(BayesianMLPConfig(1, 2), x, y, cfg, 0, False)
    with pytest.raises(ValueError, match="validation_fraction"):
        TrainingConfig(validation_fraction=1.0)


def test_cosine_schedule_anneals_the_learning_rate() -> None:
    x, y, _ = _hetero_data(300, seed=1)
    constant = TrainingConfig(max_epochs=4, patience=4, batch_size=64, learning_rate=2e-3)
    cosine = TrainingConfig(
        max_epochs=4, patience=4, batch_size=64, learning_rate=2e-3, learning_rate_schedule="cosine"
    )
    flat = train_bayesian_policy(
        BayesianMLPConfig(1, 1, hidden_sizes=(8,)), x, y, constant, 3, False
    )
    annealed = train_bayesian_policy(
        BayesianMLPConfig(1, 1, hidden_sizes=(8,)), x, y, cosine, 3, False
    )
    assert flat.history.learning_rate == [2e-3] * 4
    rates = annealed.history.learning_rate
    # Half a cosine over the 4 epochs, stepped per minibatch: 2e-3 * (1 + cos(pi k / 4)) / 2.
    np.testing.assert_allclose(rates, 1e-3 * (1 + np.cos(np.pi * np.arange(1, 5) / 4)), atol=1e-12)
    assert annealed.history.train_loss != flat.history.train_loss
    with pytest.raises(ValueError, match="learning_rate_schedule"):
        TrainingConfig(learning_rate_schedule="linear")


def test_snapshots_keep_the_weights_of_every_nth_epoch() -> None:
    x, y, _ = _hetero_data(300, seed=2)
    config = TrainingConfig(max_epochs=4, patience=4, batch_size=64, snapshot_interval=2)
    result = train_bayesian_policy(
        BayesianMLPConfig(1, 1, hidden_sizes=(8,)), x, y, config, 5, False
    )
    assert sorted(result.snapshots) == [2, 4]
    probe = torch.linspace(-1, 1, 5)[:, None]
    with torch.no_grad(), dropout_sampling(result.model, False):
        best = result.model(probe)[0]
    for epoch in (2, 4):
        policy = result.policy_at(epoch)
        assert policy is not result.model and not policy.training
        with torch.no_grad(), dropout_sampling(policy, False):
            mean = policy(probe)[0]
        assert torch.equal(mean, best) == (epoch == result.best_epoch)
    with torch.no_grad(), dropout_sampling(result.model, False):
        assert torch.equal(result.model(probe)[0], best)  # policy_at copies, never mutates
    with pytest.raises(ValueError, match="no snapshot of epoch 3"):
        result.policy_at(3)
    assert (
        train_bayesian_policy(
            BayesianMLPConfig(1, 1, hidden_sizes=(8,)), x, y, TrainingConfig(max_epochs=2), 5, False
        ).snapshots
        == {}
    )
    with pytest.raises(ValueError, match="snapshot_interval"):
        TrainingConfig(snapshot_interval=-1)


def test_training_accepts_module_and_factory() -> None:
    x, y, _ = _hetero_data(200, seed=2)
    cfg = TrainingConfig(max_epochs=1, batch_size=64, length_scale=1e-2)
    module = BayesianMLP(1, 1, hidden_sizes=(8,))
    res = train_bayesian_policy(module, x, y, cfg, 0, progress=False)
    assert res.model.core is module  # trained in place, wrapped for raw units
    assert module.config.weight_regularizer == pytest.approx(1e-4 / 160)
    assert all(
        m.dropout_regularizer == pytest.approx(2 / 160) for m in concrete_dropout_layers(module)
    )
    seen: list[tuple[float, float]] = []

    def factory(wr: float, dr: float) -> BayesianMLP:
        seen.append((wr, dr))
        return BayesianMLP(1, 1, hidden_sizes=(8,), weight_regularizer=wr, dropout_regularizer=dr)

    res = train_bayesian_policy(factory, x, y, cfg, 0, progress=False)
    assert seen == [(pytest.approx(1e-4 / 160), pytest.approx(2 / 160))]
    assert isinstance(res.model, NormalizedPolicy)
    pred = mc_predict(res.model, x[:4], np.int64(5))
    assert pred.mean.shape == (4, 1)


# ---------------------------------------------------------------- checkpoints


def _normalized_policy() -> NormalizedPolicy:
    core = BayesianMLP(3, 2, hidden_sizes=(16, 8), init_dropout_p=0.15)
    return NormalizedPolicy(
        core,
        obs_mean=np.array([1.0, -2.0, 0.5]),
        obs_std=np.array([2.0, 0.5, 1.5]),
        target_mean=np.array([3.0, -1.0]),
        target_std=np.array([4.0, 0.25]),
    )


def test_normalized_policy_maps_to_raw_units() -> None:
    policy = _normalized_policy()
    x = torch.randn(5, 3)
    set_dropout_sampling(policy, False)
    with torch.no_grad():
        mean, log_var = policy(x)
        mean_n, log_var_n = policy.core((x - policy.obs_mean) / policy.obs_std)
    assert torch.allclose(mean, mean_n * torch.tensor([4.0, 0.25]) + torch.tensor([3.0, -1.0]))
    assert torch.allclose(log_var, log_var_n + 2 * torch.log(torch.tensor([4.0, 0.25])))
    with pytest.raises(ValueError, match=r"\(batch, 3\)"):
        policy(torch.randn(5, 2))


@pytest.mark.parametrize("kind", ["mlp", "normalized"])
def test_checkpoint_round_trip(tmp_path, kind: str) -> None:
    model = BayesianMLP(3, 2, hidden_sizes=(16, 8)) if kind == "mlp" else _normalized_policy()
    with torch.no_grad():
        for layer in concrete_dropout_layers(model):
            layer.p_logit.add_(0.3)  # learned p must survive the round trip
    path = tmp_path / "policy.pt"
    extra = {"history": {"val_nll": [1.0, 0.5]}, "note": "x", "seed": 3}
    save_checkpoint(path, model, extra)
    loaded, loaded_extra = load_checkpoint(path)
    assert type(loaded) is type(model)
    assert loaded_extra == extra
    payload = torch.load(path, weights_only=True)
    assert payload["format_version"] == 1 and set(payload) == {
        "format_version",
        "model_config",
        "state_dict",
        "extra",
    }
    x = torch.randn(6, 3)
    set_dropout_sampling(model, False)
    set_dropout_sampling(loaded, False)
    with torch.no_grad():
        a, b = model(x), loaded(x)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert loaded.dropout_probabilities() == model.dropout_probabilities()
    assert [f for f in os.listdir(tmp_path)] == ["policy.pt"]  # no temp files left


def test_checkpoint_keeps_regularizer_config(tmp_path) -> None:
    model = BayesianMLP(2, 1, hidden_sizes=(4,))
    model.set_regularizers(1e-8, 1e-3)
    save_checkpoint(tmp_path / "m.pt", model)
    loaded, extra = load_checkpoint(tmp_path / "m.pt")
    assert extra == {}
    assert loaded.config == model.config
    assert all(m.dropout_regularizer == 1e-3 for m in concrete_dropout_layers(loaded))


def test_load_missing_truncated_and_garbage(tmp_path) -> None:
    missing = tmp_path / "missing.pt"
    with pytest.raises(CheckpointError, match="missing.pt"):
        load_checkpoint(missing)
    good = tmp_path / "good.pt"
    save_checkpoint(good, BayesianMLP(3, 2, hidden_sizes=(16,)))
    data = good.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated.pt.*corrupt"):
        load_checkpoint(truncated)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(CheckpointError, match="garbage.pt.*corrupt"):
        load_checkpoint(garbage)
    assert issubclass(CheckpointError, ValueError)


def _write_payload(path, **overrides) -> None:
    model = BayesianMLP(3, 2, hidden_sizes=(16,))
    payload = {
        "format_version": 1,
        "model_config": model.model_config(),
        "state_dict": model.state_dict(),
        "extra": {},
    }
    payload.update(overrides)
    torch.save(payload, path)


def test_load_rejects_bad_version_and_mismatched_state(tmp_path) -> None:
    path = tmp_path / "bad.pt"
    _write_payload(path, format_version=99)
    with pytest.raises(CheckpointError, match="bad.pt.*format_version"):
        load_checkpoint(path)

    other = BayesianMLP(3, 2, hidden_sizes=(8,)).state_dict()
    _write_payload(path, state_dict=other)
    with pytest.raises(CheckpointError, match="bad.pt.*shape mismatch"):
        load_checkpoint(path)

    state = BayesianMLP(3, 2, hidden_sizes=(16,)).state_dict()
    del state["output.layer.bias"]
    _write_payload(path, state_dict=state)
    with pytest.raises(CheckpointError, match="missing keys.*output.layer.bias"):
        load_checkpoint(path)

    state = BayesianMLP(3, 2, hidden_sizes=(16,)).state_dict()
    state["spurious"] = torch.zeros(1)
    _write_payload(path, state_dict=state)
    with pytest.raises(CheckpointError, match="unexpected keys.*spurious"):
        load_checkpoint(path)

    _write_payload(path, model_config={"type": "Nope"})
    with pytest.raises(CheckpointError, match="model_config"):
        load_checkpoint(path)


def test_failed_save_leaves_no_partial_file(tmp_path) -> None:
    model = BayesianMLP(3, 2, hidden_sizes=(16,))
    target = tmp_path / "policy.pt"
    save_checkpoint(target, model, {"v": 1})
    before = target.read_bytes()
    # Not picklable at all: torch.save fails mid-write.
    with pytest.raises(CheckpointError, match="policy.pt"):
        save_checkpoint(target, model, {"fn": lambda: 0})
    # Picklable but not weights_only-loadable: caught by the verification re-read.
    with pytest.raises(CheckpointError, match="policy.pt"):
        save_checkpoint(target, model, {"obj": _TinyConvNet})
    assert sorted(os.listdir(tmp_path)) == ["policy.pt"]
    assert target.read_bytes() == before  # the previous checkpoint is intact
    _, extra = load_checkpoint(target)
    assert extra == {"v": 1}
    # Unwritable destination (directory does not exist).
    with pytest.raises(CheckpointError, match="no_such_dir"):
        save_checkpoint(tmp_path / "no_such_dir" / "p.pt", model)
    assert sorted(os.listdir(tmp_path)) == ["policy.pt"]
    # A model without model_config() is rejected before anything is written.
    with pytest.raises(CheckpointError, match="model_config"):
        save_checkpoint(tmp_path / "conv.pt", _TinyConvNet())
    assert sorted(os.listdir(tmp_path)) == ["policy.pt"]


def test_fine_tuning_a_normalized_policy_keeps_its_scaling() -> None:
    x, y, _ = _hetero_data(300, seed=3)
    cfg = TrainingConfig(max_epochs=2, batch_size=64)
    first = train_bayesian_policy(BayesianMLPConfig(1, 1, hidden_sizes=(8,)), x, y, cfg, 0, False)
    scaling = [t.clone() for t in (first.model.obs_mean, first.model.obs_std)]
    targets = [t.clone() for t in (first.model.target_mean, first.model.target_std)]
    core = first.model.core
    # New data with other statistics (DAgger's added states): the scaling must not follow it.
    again = train_bayesian_policy(first.model, x * 3.0 + 1.0, y * 2.0 - 5.0, cfg, 1, False)
    assert again.model.core is core  # trained in place
    for kept, now in zip(
        scaling + targets,
        [
            again.model.obs_mean,
            again.model.obs_std,
            again.model.target_mean,
            again.model.target_std,
        ],
        strict=True,
    ):
        assert torch.equal(kept, now)
    with pytest.raises(ValueError, match="fine-tune expects"):
        train_bayesian_policy(first.model, np.zeros((300, 2)), y, cfg, 0, False)
