"""``TrainingConfig.memory_format``: the camera networks train in NHWC, the same arithmetic as
NCHW summed in another order, so a step's loss and a network's decisions agree to rounding.

The stated tolerance: the first step's loss within 1e-5 (relative), its gradients within 1e-4,
and a policy's decisions (mean force, state-estimate variances) within 1e-4 relative."""

import copy

import numpy as np
import pytest
import torch

from diagrams.experiments.vision.config import CartPoleVisionConfig
from diagrams.experiments.vision.learners import untrained_learner
from systems.learning import DropoutVGG, DropoutVGGConfig, TrainingConfig, train_bayesian_policy
from systems.learning.training import Trainer
from systems.policy import BayesianPolicy, PolicyConfig

SHAPE = (3, 16, 32)


def _trainer(memory_format: str) -> Trainer:
    torch.manual_seed(0)
    network = DropoutVGG(
        DropoutVGGConfig(input_shape=SHAPE, channels=(4, 8), hidden=16, output_dim=2)
    )
    rng = np.random.default_rng(0)
    frames = rng.random((40, *SHAPE), dtype=np.float32)
    targets = rng.normal(size=(40, 2))
    scaling = (np.zeros(SHAPE), np.ones(SHAPE), np.zeros(2), np.ones(2))
    config = TrainingConfig(batch_size=32, max_epochs=1, memory_format=memory_format)
    trainer = Trainer(network, scaling, config, seed=0)
    trainer.set_data(frames, targets, np.arange(32), np.arange(32, 40))
    network.train()
    return trainer


def _first_step(trainer: Trainer) -> tuple[float, list[torch.Tensor]]:
    optimizer, scheduler = trainer.make_optimizer()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(3)
        mean, log_var = trainer.core(trainer.x_train)
        loss = trainer.loss(mean, log_var, trainer.y_train)
        loss.backward()
    return float(loss.detach()), [p.grad.clone() for p in trainer.core.parameters()]


def test_channels_last_trains_in_nhwc_with_the_same_first_step():
    nchw, nhwc = _trainer("contiguous"), _trainer("channels_last")
    assert nhwc.x_train.is_contiguous(memory_format=torch.channels_last)
    assert not nchw.x_train.is_contiguous(memory_format=torch.channels_last)
    weights = [p for p in nhwc.core.parameters() if p.ndim == 4]
    assert weights and all(w.is_contiguous(memory_format=torch.channels_last) for w in weights)
    loss, gradients = _first_step(nchw)
    other_loss, other_gradients = _first_step(nhwc)
    assert other_loss == pytest.approx(loss, rel=1e-5)
    for gradient, other in zip(gradients, other_gradients, strict=True):
        torch.testing.assert_close(other, gradient, rtol=1e-4, atol=1e-6)


def test_a_channels_last_fit_round_trips_and_other_layouts_are_refused():
    rng = np.random.default_rng(1)
    frames = rng.random((48, *SHAPE), dtype=np.float32)
    targets = frames.mean(axis=(1, 2, 3))[:, None] + 0.01 * rng.normal(size=(48, 1))
    network = DropoutVGG(DropoutVGGConfig(input_shape=SHAPE, channels=(4, 8), hidden=16))
    config = TrainingConfig(batch_size=16, max_epochs=2, memory_format="channels_last")
    result = train_bayesian_policy(network, frames, targets, config, seed=0, progress=False)
    with torch.no_grad():
        mean, _ = result.model(torch.from_numpy(frames[:4]))
    assert torch.isfinite(mean).all()
    with pytest.raises(ValueError, match="TrainingConfig.memory_format must be one of"):
        TrainingConfig(memory_format="nhwc")


def test_the_camera_policys_decisions_agree_in_either_layout():
    config = CartPoleVisionConfig()
    torch.manual_seed(0)
    reference = untrained_learner(config)
    nhwc = copy.deepcopy(reference).to(memory_format=torch.channels_last)
    shape = config.camera.observation_shape
    settings = PolicyConfig(num_samples=32, sampling="head", uncertainty_of="state")
    policies = [BayesianPolicy(m, int(np.prod(shape)), settings, shape) for m in (reference, nhwc)]
    rng = np.random.default_rng(2)
    for _ in range(5):
        observation = rng.random(int(np.prod(shape)))
        decisions = []
        for policy in policies:
            torch.manual_seed(11)  # the same dropout masks for both
            decisions.append(policy.predict(observation))
        (mean, uncertainty), (other_mean, other_uncertainty) = decisions
        np.testing.assert_allclose(other_mean, mean, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(other_uncertainty, uncertainty, rtol=1e-4)
