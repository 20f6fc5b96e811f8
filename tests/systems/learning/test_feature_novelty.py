"""``FeatureNovelty``: the distance of trunk features from the training features' principal
subspace, and how a camera policy carries and reports it.

Stated tolerances: the stacked pass's novelty agrees with ``mc_predict_head``'s to ``1e-4``
relative (the trunks' grouped convolutions sum in another order); a checkpoint restores it
exactly.
"""

import numpy as np
import pytest
import torch

from systems.learning import (
    DropoutVGG,
    DropoutVGGConfig,
    NormalizedPolicy,
    PerceptionControlPolicy,
    PerceptionEnsemble,
    dropout_sampling,
    load_checkpoint,
    mc_predict,
    mc_predict_head,
    mean_predict,
    save_checkpoint,
)
from systems.learning.feature_novelty import FeatureNovelty
from systems.learning.perception_sampling import stacked_sampler
from systems.policy import BayesianPolicy, PolicyConfig, uncertainty_columns
from tests.systems.learning.test_perception_sampling import composed

SHAPE = (2, 16, 32)
STATE = 5


def _subspace_features(rows: int, width: int, dims: int, seed: int = 0) -> tuple:
    """Rows in a ``dims``-dimensional subspace plus small isotropic noise, and the basis."""
    generator = torch.Generator().manual_seed(seed)
    basis, _ = torch.linalg.qr(torch.randn(width, dims, generator=generator, dtype=torch.float64))
    coordinates = torch.randn(rows, dims, generator=generator, dtype=torch.float64) * 5.0
    noise = torch.randn(rows, width, generator=generator, dtype=torch.float64) * 0.1
    return coordinates @ basis.T + 3.0 + noise, basis


def test_fit_finds_the_subspace_and_scores_in_units_of_the_training_residual():
    features, basis = _subspace_features(2000, 40, 4)
    novelty = FeatureNovelty.fit(features, 4)
    # The kept directions span the true subspace (principal angles ~ 0).
    singular = torch.linalg.svdvals(basis.T @ novelty.basis.double())
    assert singular.min() > 0.999
    # About 1 on the training rows; the noise's share of the off-subspace variance.
    scores = novelty(features.float())
    assert scores.mean().item() == pytest.approx(1.0, rel=1e-4)
    assert novelty.scale.item() == pytest.approx(36 * 0.1**2, rel=0.1)
    # Moving along the subspace changes nothing; leaving it is seen.
    inside = features[:50] + 10.0 * basis[:, 0]
    away = torch.randn(40, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    away = away - basis @ (basis.T @ away)  # orthogonal to the subspace
    outside = features[:50] + 2.0 * away / away.norm()  # 2 units against the noise's 0.6
    assert novelty(inside.float()).mean().item() == pytest.approx(
        scores[:50].mean().item(), rel=0.05
    )
    assert novelty(outside.float()).min().item() > 5.0


def test_fit_and_scoring_reject_bad_input():
    features, _ = _subspace_features(100, 10, 2)
    with pytest.raises(ValueError, match=r"dims must be an integer in \[1, 9\]"):
        FeatureNovelty.fit(features, 10)
    with pytest.raises(ValueError, match="more than dims=8 rows"):
        FeatureNovelty.fit(features[:8], 8)
    with pytest.raises(ValueError, match=r"needs features \(rows, D\)"):
        FeatureNovelty.fit(features[0], 2)
    broken = features.clone()
    broken[3, 4] = float("nan")
    with pytest.raises(ValueError, match="not all finite"):
        FeatureNovelty.fit(broken, 2)
    novelty = FeatureNovelty.fit(features, 2)
    with pytest.raises(ValueError, match=r"expects features \(batch, 10\)"):
        novelty(torch.zeros(3, 11))
    # A non-finite feature gives a non-finite novelty (the policy then hands over).
    assert not torch.isfinite(novelty(torch.full((1, 10), float("inf")))).any()


def _member(seed: int) -> NormalizedPolicy:
    torch.manual_seed(seed)
    vgg = DropoutVGG(DropoutVGGConfig(SHAPE, STATE, channels=(4, 8), hidden=16))
    return NormalizedPolicy(
        vgg, torch.full(SHAPE, 0.4), torch.full(SHAPE, 0.3), torch.zeros(STATE), torch.ones(STATE)
    )


def _policy(members: int) -> PerceptionControlPolicy:
    perception = PerceptionEnsemble([_member(seed) for seed in range(members)])
    return composed(perception, control_mean=0.0, control_scale=1.0)


def _training_frames(batch: int, seed: int = 0) -> torch.Tensor:
    """Frames of one family: a dark bar at a random column on a grey background."""
    generator = torch.Generator().manual_seed(seed)
    frames = torch.full((batch, *SHAPE), 0.4)
    columns = torch.randint(2, SHAPE[2] - 2, (batch,), generator=generator)
    for row, column in enumerate(columns.tolist()):
        frames[row, :, 4:14, column : column + 2] = 0.05
    return frames


def _fitted(members: int = 2) -> tuple[PerceptionControlPolicy, torch.Tensor]:
    model = _policy(members)
    frames = _training_frames(600)
    with torch.no_grad(), dropout_sampling(model.feature_dropout_layers(), False):
        model.set_novelty(FeatureNovelty.fit(model.features(frames), 8))
    return model, frames


def test_the_policy_reports_novelty_higher_on_frames_unlike_its_training_ones():
    model, frames = _fitted()
    familiar = mc_predict_head(model, _training_frames(64, seed=1), 4).novelty
    unlike = _training_frames(64, seed=1)
    unlike[:, :, 1:4, 3:12] = 1.0  # a bright object where training frames had none
    novel = mc_predict_head(model, unlike, 4).novelty
    assert familiar.shape == (64,)
    assert familiar.median() < 2.0
    assert novel.median() > 3.0 * familiar.median()
    # The full scheme samples the trunk's masks: it reports no novelty.
    assert mc_predict(model, frames[:4], 4).novelty is None


@pytest.mark.parametrize("members", [1, 3])
def test_the_stacked_pass_reports_the_reference_novelty(members):
    model = _policy(members) if members > 1 else None
    if model is None:
        model = PerceptionControlPolicy(_member(0), _policy(2).controller).eval()
    frames = _training_frames(300)
    with torch.no_grad(), dropout_sampling(model.feature_dropout_layers(), False):
        model.set_novelty(FeatureNovelty.fit(model.features(frames), 6))
    sampler = stacked_sampler(model)
    assert sampler is not None
    x = _training_frames(5, seed=3)
    x[2, :, 2:5, 5:9] = 0.9
    expected = mc_predict_head(model, x, 6).novelty
    got = sampler(x, 6).novelty
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5)


def test_a_checkpoint_restores_the_novelty(tmp_path):
    model, _ = _fitted()
    save_checkpoint(tmp_path / "policy.pt", model)
    loaded, _ = load_checkpoint(tmp_path / "policy.pt")
    assert loaded.novelty is not None and loaded.novelty.dims == 8
    x = _training_frames(4, seed=5)
    torch.testing.assert_close(
        mc_predict_head(loaded, x, 2).novelty, mc_predict_head(model, x, 2).novelty
    )
    # Without one, the checkpoint has none.
    model.set_novelty(None)
    save_checkpoint(tmp_path / "plain.pt", model)
    assert load_checkpoint(tmp_path / "plain.pt")[0].novelty is None


def test_set_novelty_checks_the_feature_width():
    model = _policy(2)
    with pytest.raises(ValueError, match="novelty expects features of width 7"):
        model.set_novelty(FeatureNovelty(7, 2))


@pytest.mark.parametrize("sampling", ["head", "mean"])
def test_the_policy_system_reads_the_novelty_and_hands_over_on_bad_input(sampling):
    model, _ = _fitted()
    size = int(np.prod(SHAPE))
    policy = BayesianPolicy(
        model,
        size,
        PolicyConfig(num_samples=4, sampling=sampling, uncertainty_of="novelty"),
        observation_shape=SHAPE,
    )
    frame = _training_frames(1, seed=7)[0]
    control, uncertainty = policy.predict(frame.numpy().reshape(-1))
    prediction = (mc_predict_head if sampling == "head" else mean_predict)(model, frame[None], 4)
    if sampling == "mean":  # nothing sampled: the reference's force itself
        assert control[0] == pytest.approx(prediction.mean.item(), rel=1e-5, abs=1e-6)
    assert uncertainty[0] == uncertainty[1] == pytest.approx(prediction.novelty.item(), rel=1e-5)
    assert uncertainty[2] == 0.0
    assert np.isfinite(control).all()
    bad = frame.numpy().reshape(-1).copy()
    bad[10] = np.nan
    control, uncertainty = policy.predict(bad)
    assert np.isnan(control).all() and np.isinf(uncertainty).all()
    # Novelty needs a fitted one and the fast scheme.
    with pytest.raises(ValueError, match="uncertainty_of 'novelty' needs the 'head' or 'mean'"):
        BayesianPolicy(model, size, PolicyConfig(sampling="full", uncertainty_of="novelty"), SHAPE)
    model.set_novelty(None)
    with pytest.raises(ValueError, match="a fitted novelty"):
        BayesianPolicy(model, size, PolicyConfig(sampling="head", uncertainty_of="novelty"), SHAPE)
    with pytest.raises(ValueError, match="needs a model with a fitted novelty"):
        uncertainty_columns(mc_predict_head(model, frame[None], 2), "novelty")


def test_the_deterministic_pass_needs_a_signal_it_does_not_sample():
    with pytest.raises(ValueError, match="PolicyConfig.sampling 'mean'.*uncertainty_of 'novelty'"):
        PolicyConfig(sampling="mean", uncertainty_of="control").validate()
    PolicyConfig(sampling="mean", uncertainty_of="state").validate()  # the ensemble's mixture
    with pytest.raises(ValueError, match="sampling 'mean' needs a model with a convolutional"):
        mlp = _policy(2).controller
        BayesianPolicy(mlp, STATE, PolicyConfig(sampling="mean", uncertainty_of="novelty"))
