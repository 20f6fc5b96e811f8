"""DropoutVGG and the fast (trunk-once) MC scheme."""

import numpy as np
import pytest
import torch

from systems.learning import (
    DropoutVGG,
    DropoutVGGConfig,
    NormalizedPolicy,
    SpatialConcreteDropout,
    TrainingConfig,
    concrete_dropout_layers,
    dropout_sampling,
    load_checkpoint,
    mc_predict,
    mc_predict_head,
    mc_predict_sequential,
    save_checkpoint,
    train_bayesian_policy,
)
from systems.learning.prediction import _split_model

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
    from systems.learning import BayesianMLP, BayesianMLPConfig, PerceptionControlPolicy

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
    from systems.learning import PerceptionControlPolicy

    model = _perception_control().eval()
    x = torch.rand(6, 2, 16, 32)
    with torch.no_grad():
        estimate = model.state_estimate(x)
    assert estimate.shape == (6, 5)
    # The (sin, cos) estimate is projected onto the unit circle before the controller.
    np.testing.assert_allclose(estimate[:, 2] ** 2 + estimate[:, 3] ** 2, 1.0, rtol=1e-5)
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


def test_perception_control_fast_scheme_runs_the_conv_trunk_once():
    model = _perception_control(seed=2).eval()
    x = torch.rand(3, 2, 16, 32)
    torch.manual_seed(5)
    fast = mc_predict_head(model, x, 64)
    # The head scheme: the perception's conv trunk once with its spatial dropout off, then MC
    # over the perception's dense head and the controller. Rebuild it by hand.
    trunk = [m for m in model.perception.modules() if isinstance(m, SpatialConcreteDropout)]
    assert trunk and model.feature_dropout_layers() == trunk
    with torch.no_grad(), dropout_sampling(model, True):
        for layer in trunk:
            layer.sample = False
        features = model.features(x)
        for layer in trunk:
            layer.sample = True
        torch.manual_seed(5)
        mean, log_var, state_mean, _ = model.head_with_state(features.repeat(64, 1))
    means = mean.reshape(64, 3, 1)
    torch.testing.assert_close(fast.mean, means.mean(0))
    torch.testing.assert_close(fast.epistemic, means.var(0, unbiased=False))
    # The state estimate's moments come from the same draws, in units of its label std.
    states = state_mean.reshape(64, 3, 5) / model.state_scale
    torch.testing.assert_close(fast.state.mean, states.mean(0))
    torch.testing.assert_close(fast.state.epistemic, states.var(0, unbiased=False))
    assert bool((fast.state.epistemic > 0).all())  # the dense head's dropout reaches the state
    # Full MC also samples the conv trunk: more state variance on the same inputs.
    torch.manual_seed(5)
    full = mc_predict(model, x, 64)
    assert bool((full.epistemic > 0).all())
    assert float(full.state.epistemic.sum()) > float(fast.state.epistemic.sum())
    # The sequential baseline reports the same kind of state moments.
    assert mc_predict_sequential(model, x, 4).state.epistemic.shape == (3, 5)


def _vgg_member(shape: tuple[int, int, int]) -> NormalizedPolicy:
    vgg = DropoutVGG(DropoutVGGConfig(input_shape=shape, output_dim=5, channels=(4, 8), hidden=16))
    return NormalizedPolicy(
        vgg, torch.zeros(shape), torch.ones(shape), torch.zeros(5), torch.ones(5)
    )


def _ensemble_policy(members: int = 3):
    from systems.learning import PerceptionControlPolicy, PerceptionEnsemble

    parts = [_perception_control(seed=10 + m) for m in range(members)]
    ensemble = PerceptionEnsemble([part.perception for part in parts])
    return PerceptionControlPolicy(ensemble, parts[0].controller).eval(), parts


def test_perception_ensemble_is_the_mixture_of_its_members():
    model, parts = _ensemble_policy(3)
    ensemble = model.perception
    x = torch.rand(4, 2, 16, 32)
    with torch.no_grad(), dropout_sampling(model, False):
        mean, log_var = ensemble(x)
        outputs = [part.perception(x) for part in parts]
    means = torch.stack([m for m, _ in outputs])
    variance = torch.stack([lv.exp() for _, lv in outputs]).mean(0) + means.var(0, unbiased=False)
    torch.testing.assert_close(mean, means.mean(0))
    torch.testing.assert_close(log_var, torch.log(variance))
    # Sampling: every row is one member's draw, dealt in balance (rows / M each).
    torch.manual_seed(0)
    with torch.no_grad(), dropout_sampling(model, True):
        drawn, _ = ensemble(x[:1].repeat(9, 1, 1, 1))
        torch.manual_seed(0)
        owners = ensemble._deal(9, x.device)
        assert [len(rows) for rows in owners] == [3, 3, 3]
    with torch.no_grad(), dropout_sampling(model, False):
        member_means = torch.stack([part.perception(x[:1])[0][0] for part in parts])
    # Tiny drop rates: each draw lies near its own member's deterministic mean.
    with torch.no_grad():
        for member, rows in enumerate(owners):
            nearest = (drawn[rows, None, :] - member_means[None]).norm(dim=2).argmin(1)
            assert bool((nearest == member).all())
    # Members that disagree make the state's epistemic variance far larger than one member's.
    torch.manual_seed(1)
    mixed = mc_predict(model, x, 30).state.epistemic.sum(1)
    torch.manual_seed(1)
    single = mc_predict(parts[0], x, 30).state.epistemic.sum(1)
    assert bool((mixed > 3 * single).all())
    torch.manual_seed(1)
    fast = mc_predict_head(model, x, 30).state.epistemic.sum(1)
    assert bool((fast > 3 * single).all())


def test_perception_ensemble_round_trips_and_rejects_mismatched_members(tmp_path):
    from systems.learning import PerceptionEnsemble

    model, parts = _ensemble_policy(2)
    save_checkpoint(tmp_path / "ensemble.pt", model)
    loaded, _ = load_checkpoint(tmp_path / "ensemble.pt")
    assert isinstance(loaded.perception, PerceptionEnsemble) and len(loaded.perception) == 2
    x = torch.rand(3, 2, 16, 32)
    for predict in (mc_predict, mc_predict_head):
        torch.manual_seed(4)
        want = predict(model, x, 8)
        torch.manual_seed(4)
        got = predict(loaded, x, 8)
        torch.testing.assert_close(got.mean, want.mean)
        torch.testing.assert_close(got.state.epistemic, want.state.epistemic)
    with pytest.raises(ValueError, match="at least one member"):
        PerceptionEnsemble([])
    narrow = DropoutVGG(
        DropoutVGGConfig(input_shape=(2, 16, 32), output_dim=3, channels=(4, 8), hidden=16)
    )
    other = NormalizedPolicy(
        narrow, torch.zeros(2, 16, 32), torch.ones(2, 16, 32), torch.zeros(3), torch.ones(3)
    )
    with pytest.raises(ValueError, match="predicts 3 features"):
        PerceptionEnsemble([parts[0].perception, other])
    with pytest.raises(ValueError, match="input_shape"):
        PerceptionEnsemble([parts[0].perception, _vgg_member((1, 16, 32))])


def test_the_batched_trunks_equal_the_members_loop_and_refuse_sampling_dropout():
    model, parts = _ensemble_policy(3)
    ensemble = model.perception
    x = torch.rand(5, 2, 16, 32)
    with torch.no_grad(), dropout_sampling(model, False):
        looped = ensemble.features(x)
        batched = ensemble.batched_features(x)
        own = [_split_model(parts[m].perception)[0](x) for m in range(3)]
    width = own[0].shape[1]
    assert batched.shape == looped.shape == (5, 3 * width)
    torch.testing.assert_close(batched, looped, rtol=1e-5, atol=1e-6)
    for member in range(3):  # each block is that member's own trunk, not member 0's
        torch.testing.assert_close(batched[:, member * width : (member + 1) * width], own[member])
    with torch.no_grad(), dropout_sampling(model, True), pytest.raises(ValueError, match="off"):
        ensemble.batched_features(x)


def test_auxiliary_target_policy_reads_the_control_of_the_multi_output_network(tmp_path):
    """Fitted on the force and the state, the policy reports the force's moments alone: the
    same draws as the whole network's first output under both MC schemes, through a
    checkpoint too; a control width that leaves no auxiliary output is refused."""
    from systems.learning import AuxiliaryTargetPolicy

    rng = np.random.default_rng(1)
    images = rng.uniform(size=(192, 2, 16, 32)).astype(np.float32)
    force = (images[:, 0, :, :16].mean(axis=(1, 2)) - images[:, 1].mean(axis=(1, 2))) * 10.0
    state = np.column_stack([images[:, 0].mean(axis=(1, 2)), images[:, 1].std(axis=(1, 2))])
    config = DropoutVGGConfig(input_shape=(2, 16, 32), output_dim=3, channels=(4, 8), hidden=16)
    result = train_bayesian_policy(
        lambda wr, dr: DropoutVGG(config),
        images,
        np.column_stack([force, state]),
        TrainingConfig(max_epochs=2, patience=2, batch_size=64),
        seed=0,
        progress=False,
    )
    network = result.model
    policy = AuxiliaryTargetPolicy(network).eval()
    assert policy.output_dim == 1 and policy.input_shape == (2, 16, 32)
    x = torch.as_tensor(images[:5])
    controls = {}
    for predict in (mc_predict_head, mc_predict):
        torch.manual_seed(4)
        whole = predict(network, x, 16)
        torch.manual_seed(4)
        controls[predict] = control = predict(policy, x, 16)
        assert control.mean.shape == (5, 1)
        torch.testing.assert_close(control.mean, whole.mean[:, :1])
        torch.testing.assert_close(control.total, whole.total[:, :1])
    save_checkpoint(tmp_path / "auxiliary.pt", policy)
    loaded, _ = load_checkpoint(tmp_path / "auxiliary.pt")
    assert isinstance(loaded, AuxiliaryTargetPolicy)
    torch.manual_seed(4)
    torch.testing.assert_close(mc_predict_head(loaded, x, 16).mean, controls[mc_predict_head].mean)
    with pytest.raises(ValueError, match="control_dim"):
        AuxiliaryTargetPolicy(network, 3)
