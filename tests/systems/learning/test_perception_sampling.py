"""The stacked passes (``StackedPerceptionSampler``) against their references, member after
member: the fast scheme's against ``mc_predict_head``, the deterministic one against
``mean_predict``.

Stated tolerances: the trunk features, every moment with dropout switched off, the
deterministic pass's moments and the features' novelty agree to ``1e-5`` relative (grouped
convolutions sum in another order); with dropout sampled the two draw other random numbers,
so their moments agree in distribution: at ``K = 20000`` the means within five standard
errors and the epistemic variances within 5 %.
"""

import numpy as np
import pytest
import torch

from systems.learning import (
    BayesianMLP,
    BayesianMLPConfig,
    DropoutVGG,
    DropoutVGGConfig,
    FeatureNovelty,
    NormalizedPolicy,
    PerceptionControlPolicy,
    PerceptionEnsemble,
    concrete_dropout_layers,
    dropout_sampling,
    mc_predict_head,
    mean_predict,
)
from systems.learning.perception_sampling import stacked_sampler

SHAPE = (3, 16, 32)
STATE = 5
TOLERANCE = {"rtol": 1e-5, "atol": 1e-6}


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _member(seed: int, config: DropoutVGGConfig | None = None) -> NormalizedPolicy:
    torch.manual_seed(seed)
    vgg = DropoutVGG(config or DropoutVGGConfig(SHAPE, STATE, channels=(4, 8), hidden=16))
    generator = torch.Generator().manual_seed(seed)
    return NormalizedPolicy(
        vgg,
        torch.rand(SHAPE, generator=generator) * 0.2 + 0.3,
        torch.rand(SHAPE, generator=generator) * 0.5 + 0.5,
        torch.randn(STATE, generator=generator),
        torch.rand(STATE, generator=generator) + 0.5,
    )


def composed(perception, control_mean: float = 0.5, control_scale: float = 2.0):
    """``perception`` and a small seeded Bayesian MLP controller, in eval mode."""
    torch.manual_seed(10)
    controller = NormalizedPolicy(
        BayesianMLP(config=BayesianMLPConfig(input_dim=STATE, output_dim=1, hidden_sizes=(8,))),
        torch.zeros(STATE),
        torch.ones(STATE),
        torch.tensor([control_mean]),
        torch.tensor([control_scale]),
    )
    return PerceptionControlPolicy(perception, controller).eval()


def _policy(members: int) -> PerceptionControlPolicy:
    if members == 1:
        return composed(_member(0))
    return composed(PerceptionEnsemble([_member(seed) for seed in range(members)]))


def _frames(batch: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(batch, *SHAPE, generator=torch.Generator().manual_seed(seed))


def _deterministic(model: PerceptionControlPolicy) -> None:
    """Drop rates so small that every mask is 1 to float precision (still sampled)."""
    with torch.no_grad():
        for layer in concrete_dropout_layers(model):
            layer.p_logit.fill_(-40.0)


def _assert_moments_close(got, expected) -> None:
    for part in ("mean", "epistemic", "aleatoric", "total"):
        for source in ("control", "state"):
            a = getattr(got if source == "control" else got.state, part)
            b = getattr(expected if source == "control" else expected.state, part)
            np.testing.assert_allclose(a.numpy(), b.numpy(), **TOLERANCE, err_msg=part)


@pytest.mark.parametrize("members", [1, 2, 3])
def test_the_stacked_trunks_are_the_members_trunks(members) -> None:
    model = _policy(members)
    sampler = stacked_sampler(model)
    x = _frames(4)
    with torch.inference_mode(), dropout_sampling(model.feature_dropout_layers(), False):
        expected = model.features(x)
        got = sampler.features(x, sampler.stacked())
    assert got.shape == (members, 4, expected.shape[1] // members)
    stacked_side_by_side = got.transpose(0, 1).reshape(4, -1)
    np.testing.assert_allclose(stacked_side_by_side.numpy(), expected.numpy(), **TOLERANCE)


@pytest.mark.parametrize(("members", "draws"), [(1, 8), (2, 32), (3, 7)])
def test_every_moment_equals_the_reference_when_every_mask_is_one(members, draws) -> None:
    model = _policy(members)
    _deterministic(model)
    sampler = stacked_sampler(model)
    x = _frames(3, seed=1)
    got = sampler(x, draws)
    for row in range(3):  # the reference deals draws over the whole batch: one at a time
        expected = mc_predict_head(model, x[row : row + 1], draws)
        one = type(got)(
            got.mean[row : row + 1],
            got.epistemic[row : row + 1],
            got.aleatoric[row : row + 1],
            got.total[row : row + 1],
            type(got)(
                *(
                    getattr(got.state, f)[row : row + 1]
                    for f in ("mean", "epistemic", "aleatoric", "total")
                )
            ),
        )
        _assert_moments_close(one, expected)
    if members > 1:  # the members disagree, so the draws' split between them shows
        assert float(got.state.epistemic.sum()) > 1e-4


def test_sampled_moments_agree_with_the_reference_in_distribution() -> None:
    model = _policy(2)
    with torch.no_grad():
        for index, layer in enumerate(concrete_dropout_layers(model)):
            layer.p_logit.fill_(-2.5 + 0.2 * index)  # p from 0.08 up, a rate per layer
    x = _frames(1, seed=2)
    draws = 20000
    torch.manual_seed(0)
    got = stacked_sampler(model)(x, draws)
    torch.manual_seed(1)
    expected = mc_predict_head(model, x, draws)
    for a, b in ((got, expected), (got.state, expected.state)):
        standard_error = torch.sqrt(2 * b.epistemic / draws)  # of the difference of two means
        assert torch.all(torch.abs(a.mean - b.mean) < 5 * standard_error + 1e-7)
        np.testing.assert_allclose(a.epistemic.numpy(), b.epistemic.numpy(), rtol=0.05)
        np.testing.assert_allclose(a.aleatoric.numpy(), b.aleatoric.numpy(), rtol=0.05)


def test_the_stacked_weights_follow_an_optimiser_step() -> None:
    model = _policy(2)
    _deterministic(model)
    sampler = stacked_sampler(model)
    x = _frames(1, seed=3)
    before = sampler(x, 4)
    optimiser = torch.optim.SGD(model.parameters(), lr=0.5)
    mean, _ = model(x)
    mean.sum().backward()
    optimiser.step()
    after = sampler(x, 4)
    assert not torch.allclose(after.state.mean, before.state.mean)
    _assert_moments_close(after, mc_predict_head(model, x, 4))


def test_models_the_stacked_pass_cannot_run_keep_the_reference() -> None:
    mlp = BayesianMLP(config=BayesianMLPConfig(input_dim=STATE, output_dim=1))
    assert stacked_sampler(mlp) is None
    model = _policy(2)
    wider = DropoutVGGConfig(SHAPE, STATE, channels=(4, 8), hidden=32)
    mixed = PerceptionControlPolicy(
        PerceptionEnsemble([_member(0), _member(1, wider)]), model.controller
    )
    assert stacked_sampler(mixed) is None  # members of two architectures


def _with_novelty(model: PerceptionControlPolicy) -> PerceptionControlPolicy:
    with torch.inference_mode(), dropout_sampling(model.feature_dropout_layers(), False):
        features = model.features(_frames(16, seed=9))
    model.set_novelty(FeatureNovelty.fit(features.clone(), dims=3))
    return model


@pytest.mark.parametrize("members", [1, 2, 3])
def test_the_deterministic_pass_equals_its_reference(members) -> None:
    model = _with_novelty(_policy(members))
    sampler = stacked_sampler(model)
    x = _frames(3, seed=4)
    generator_state = torch.get_rng_state()
    got = sampler.mean(x)
    assert torch.equal(torch.get_rng_state(), generator_state)  # nothing is drawn
    expected = mean_predict(model, x)
    _assert_moments_close(got, expected)
    np.testing.assert_allclose(got.novelty.numpy(), expected.novelty.numpy(), **TOLERANCE)
    assert torch.equal(got.epistemic, torch.zeros_like(got.epistemic))
    assert torch.equal(sampler.mean(x).mean, got.mean)  # the same decision every time


@pytest.mark.parametrize("members", [1, 2])
def test_the_deterministic_reference_is_the_network_with_dropout_off(members) -> None:
    model = _policy(members)
    x = _frames(2, seed=5)
    with torch.inference_mode(), dropout_sampling(model, False):
        mean, log_var, state_mean, state_log_var = model.forward_with_state(x)
    got = mean_predict(model, x)
    np.testing.assert_allclose(got.mean.numpy(), mean.numpy(), **TOLERANCE)
    np.testing.assert_allclose(got.aleatoric.numpy(), log_var.exp().numpy(), **TOLERANCE)
    scale = model.state_scale
    np.testing.assert_allclose(got.state.mean.numpy(), (state_mean / scale).numpy(), **TOLERANCE)
    assert all(layer.sample for layer in concrete_dropout_layers(model))  # flags restored
