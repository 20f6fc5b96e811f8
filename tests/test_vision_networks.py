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
