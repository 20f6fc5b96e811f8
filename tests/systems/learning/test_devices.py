"""Where a fit runs: the device names, the fit handing its network back on the CPU, the camera
job's ``training_device`` and the command line's ``--device``."""

import numpy as np
import pytest
import torch

from diagrams.experiments.cartpole_state import CartPoleStateConfig
from diagrams.experiments.vision.config import CartPoleVisionConfig
from diagrams.runtime.cli import load_config, parse_job_arguments
from systems.learning import (
    BayesianMLPConfig,
    TrainingConfig,
    device_key,
    resolve_device,
    train_bayesian_policy,
)

HAS_CUDA = torch.cuda.is_available()


def test_auto_is_cuda_where_present_and_the_cpu_otherwise():
    assert resolve_device("auto").type == ("cuda" if HAS_CUDA else "cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    assert device_key("cpu") == "cpu"


@pytest.mark.parametrize("name", ["gpu", "cuda:x", "CPU", "", "cuda:-1"])
def test_an_unknown_device_is_an_error_naming_the_field(name):
    with pytest.raises(ValueError, match=r"Config\.training_device must be one of auto, cpu"):
        resolve_device(name, "Config.training_device")


@pytest.mark.skipif(HAS_CUDA, reason="this machine has a CUDA device")
def test_a_cuda_device_on_a_machine_without_one_is_refused():
    with pytest.raises(ValueError, match="training_device is 'cuda', but this machine has no CUDA"):
        resolve_device("cuda", "training_device")
    config = load_config(CartPoleVisionConfig, text="training_device: cuda:0")
    with pytest.raises(ValueError, match="CartPoleVisionConfig.training_device"):
        config.validate()


def _fit(device):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(96, 3))
    y = np.sin(x[:, :1]) + 0.1 * rng.normal(size=(96, 1))
    config = TrainingConfig(batch_size=32, max_epochs=3, patience=3, snapshot_interval=1)
    spec = BayesianMLPConfig(input_dim=3, output_dim=1, hidden_sizes=(8,))
    return train_bayesian_policy(spec, x, y, config, seed=1, progress=False, device=device)


def _weights(result):
    return {k: v.clone() for k, v in result.model.state_dict().items()}


def test_naming_the_cpu_trains_the_same_weights_as_the_default():
    reference = _weights(_fit("cpu"))
    for device in (torch.device("cpu"), "cpu"):
        again = _weights(_fit(device))
        assert all(torch.equal(reference[k], again[k]) for k in reference)


@pytest.mark.skipif(not HAS_CUDA, reason="needs a CUDA device")
def test_a_cuda_fit_hands_its_network_and_snapshots_back_on_the_cpu():
    result = _fit("cuda")
    assert {p.device.type for p in result.model.parameters()} == {"cpu"}
    assert {t.device.type for s in result.snapshots.values() for t in s.values()} == {"cpu"}
    cpu = _weights(_fit("cpu"))
    gpu = _weights(result)
    assert all(torch.allclose(cpu[k], gpu[k], atol=1e-3) for k in cpu)


def test_the_command_line_sets_the_camera_jobs_device_and_refuses_a_job_without_one():
    config, _ = parse_job_arguments(
        ["--config_name", "tiny", "--device", "cpu"],
        "camera",
        CartPoleVisionConfig,
        "cartpole_vision",
    )
    assert config.training_device == "cpu"
    with pytest.raises(SystemExit):
        parse_job_arguments(["--device", "cpu"], "state", CartPoleStateConfig, "cartpole_state")
