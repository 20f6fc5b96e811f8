"""DropoutVGG and the fast (trunk-once) MC scheme."""

import numpy as np
import pytest
import torch

from systems.networks import (
    DropoutVGG,
    DropoutVGGConfig,
    NormalizedPolicy,
    SpatialConcreteDropout,
    TrainingConfig,
    concrete_dropout_layers,
    load_checkpoint,
    mc_predict,
    mc_predict_head,
    save_checkpoint,
    train_bayesian_policy,
)

SMALL = DropoutVGGConfig(input_shape=(2, 16, 32), channels=(4, 8), convs_per_block=2, hidden=16)


def test_layout_outputs_and_dropout_everywhere():
    torch.manual_seed(0)
    model = DropoutVGG(SMALL)
    mean, log_var = model(torch.rand(5, 2, 16, 32))
    assert mean.shape == (5, 1) and log_var.shape == (5, 1)
    layers = concrete_dropout_layers(model)
    spatial = [layer for layer in layers if isinstance(layer, SpatialConcreteDropout)]
    assert len(spatial) == 4 and len(layers) == 6  # every conv and both dense layers
    with pytest.raises(ValueError, match="divisible"):
        DropoutVGGConfig(input_shape=(2, 10, 32), channels=(4, 8))
    # Without input dropout the first convolution sees every frame of the stack.
    import dataclasses

    plain_input = DropoutVGG(dataclasses.replace(SMALL, input_dropout=False))
    assert isinstance(plain_input.trunk[0], torch.nn.Conv2d)
    assert len(concrete_dropout_layers(plain_input)) == 5


def test_faithful_variance_same_outputs_but_no_variance_gradient_into_the_features():
    import dataclasses

    torch.manual_seed(3)
    joint = DropoutVGG(SMALL)
    faithful = DropoutVGG(dataclasses.replace(SMALL, faithful_variance=True))
    faithful.load_state_dict(joint.state_dict())
    x = torch.rand(4, 2, 16, 32)
    for sampling in (False, True):
        for model in (joint, faithful):
            for layer in concrete_dropout_layers(model):
                layer.sample = sampling
        torch.manual_seed(7)  # the same masks for both: the faithful head reuses one mask
        expected = joint(x)
        torch.manual_seed(7)
        actual = faithful(x)
        for a, b in zip(actual, expected, strict=True):
            torch.testing.assert_close(a, b)
    # The log-variance reaches only the output layer's own parameters.
    faithful.zero_grad()
    faithful(x)[1].sum().backward()
    output_parameters = {id(p) for p in faithful.output.layer.parameters()}
    for parameter in faithful.parameters():
        if id(parameter) not in output_parameters:
            assert parameter.grad is None or torch.all(parameter.grad == 0)
    assert torch.any(faithful.output.layer.weight.grad != 0)
    # The mean still trains the whole network.
    faithful.zero_grad()
    faithful(x)[0].sum().backward()
    assert torch.any(faithful.dense.layer.weight.grad != 0)
    assert DropoutVGGConfig.from_dict(faithful.config.to_dict()).faithful_variance
    # A checkpoint written before the field existed loads with the paper's joint layer.
    old = joint.config.to_dict()
    del old["faithful_variance"]
    assert DropoutVGGConfig.from_dict(old).faithful_variance is False


def test_head_scheme_samples_only_the_head():
    torch.manual_seed(1)
    model = DropoutVGG(SMALL).eval()
    x = torch.rand(3, 2, 16, 32)
    fast = mc_predict_head(model, x, 64)
    full = mc_predict(model, x, 64)
    assert torch.all(fast.epistemic > 0) and torch.all(full.epistemic > 0)
    # With the head's dropout probabilities ~0 the fast scheme has no epistemic variance
    # left, while full MC still samples the trunk.
    with torch.no_grad():
        model.dense.p_logit.fill_(-30.0)
        model.output.p_logit.fill_(-30.0)
    assert torch.all(mc_predict_head(model, x, 16).epistemic < 1e-10)
    assert torch.all(mc_predict(model, x, 16).epistemic > 1e-6)
    assert all(layer.sample for layer in concrete_dropout_layers(model)[:4])  # trunk restored


def test_head_scheme_matches_full_mc_when_the_trunk_has_no_dropout():
    torch.manual_seed(2)
    model = DropoutVGG(SMALL).eval()
    for layer in concrete_dropout_layers(model)[:4]:
        with torch.no_grad():
            layer.p_logit.fill_(-30.0)  # p ~ 1e-13: the trunk is deterministic either way
    x = torch.rand(2, 2, 16, 32)
    fast = mc_predict_head(model, x, 4000)
    full = mc_predict(model, x, 4000)
    torch.testing.assert_close(fast.mean, full.mean, atol=0.02, rtol=0.05)
    torch.testing.assert_close(fast.epistemic, full.epistemic, atol=1e-3, rtol=0.25)


def test_trains_on_images_and_round_trips_through_a_checkpoint(tmp_path):
    rng = np.random.default_rng(0)
    images = rng.uniform(size=(256, 2, 16, 32)).astype(np.float32)
    targets = images[:, 0, :, :16].mean(axis=(1, 2)) - images[:, 0, :, 16:].mean(axis=(1, 2))
    result = train_bayesian_policy(
        lambda wr, dr: DropoutVGG(SMALL),
        images,
        targets[:, None] * 10.0,
        TrainingConfig(max_epochs=3, patience=3, batch_size=64),
        seed=0,
        progress=False,
    )
    assert isinstance(result.model, NormalizedPolicy)
    path = tmp_path / "vgg.pt"
    save_checkpoint(path, result.model)
    loaded, _ = load_checkpoint(path)
    x = torch.as_tensor(images[:4])
    torch.manual_seed(3)
    a = mc_predict_head(result.model, x, 8)
    torch.manual_seed(3)
    b = mc_predict_head(loaded, x, 8)
    torch.testing.assert_close(a.mean, b.mean)
    torch.testing.assert_close(a.total, b.total)


def _perception_control(seed: int = 0):
    from systems.networks import BayesianMLP, BayesianMLPConfig, PerceptionControlPolicy

    torch.manual_seed(seed)
    vgg = DropoutVGG(
        DropoutVGGConfig(input_shape=(2, 16, 32), output_dim=5, channels=(4, 8), hidden=16)
    )
    perception = NormalizedPolicy(
        vgg,
        torch.full((2, 16, 32), 0.5),
        torch.full((2, 16, 32), 0.2),
        torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0]),
        torch.tensor([1.0, 2.0, 0.5, 0.5, 3.0]),
    )
    mlp = BayesianMLP(config=BayesianMLPConfig(input_dim=5, output_dim=1, hidden_sizes=(8,)))
    controller = NormalizedPolicy(
        mlp, torch.zeros(5), torch.ones(5), torch.zeros(1), torch.full((1,), 4.0)
    )
    return PerceptionControlPolicy(perception, controller)


def test_perception_control_policy_composes_projects_and_round_trips(tmp_path):
    from systems.networks import PerceptionControlPolicy

    model = _perception_control().eval()
    x = torch.rand(6, 2, 16, 32)
    with torch.no_grad():
        features = model.features(x)
    assert features.shape == (6, 5)
    # The (sin, cos) estimate is projected onto the unit circle before the controller.
    np.testing.assert_allclose(features[:, 2] ** 2 + features[:, 3] ** 2, 1.0, rtol=1e-5)
    assert model.input_shape == (2, 16, 32) and model.output_dim == 1
    save_checkpoint(tmp_path / "composite.pt", model)
    loaded, _ = load_checkpoint(tmp_path / "composite.pt")
    assert isinstance(loaded, PerceptionControlPolicy)
    torch.manual_seed(3)
    want = mc_predict(model, x, 16)
    torch.manual_seed(3)
    got = mc_predict(loaded, x, 16)
    torch.testing.assert_close(got.mean, want.mean)
    torch.testing.assert_close(got.total, want.total)
    with pytest.raises(ValueError, match="controller input shape"):
        PerceptionControlPolicy(model.perception, model.perception)
    with pytest.raises(ValueError, match="unit_pairs"):
        PerceptionControlPolicy(model.perception, model.controller, [(2, 7)])


def test_perception_control_fast_scheme_runs_the_perception_once():
    model = _perception_control(seed=2).eval()
    x = torch.rand(3, 2, 16, 32)
    torch.manual_seed(5)
    fast = mc_predict_head(model, x, 64)
    # The head scheme: the state estimate with every perception dropout layer off, then MC
    # over the controller alone. Rebuild it by hand.
    from systems.networks import dropout_sampling

    with torch.no_grad(), dropout_sampling(model.perception, False):
        features = model.features(x)
    torch.manual_seed(5)
    by_hand = mc_predict(model.controller, features, 64)
    torch.testing.assert_close(fast.mean, by_hand.mean)
    torch.testing.assert_close(fast.epistemic, by_hand.epistemic)
    # Full MC also samples the perception: more epistemic variance on the same inputs.
    torch.manual_seed(5)
    full = mc_predict(model, x, 64)
    assert bool((full.epistemic > 0).all())
