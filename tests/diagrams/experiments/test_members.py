"""The perception members fitted side by side: the same weights wherever and with whatever
other members a member is fitted."""

import functools

import numpy as np
import torch

from diagrams.experiments.vision.members import MemberFit, fit_members, threads_per_member
from diagrams.experiments.vision.perception import _perception_network
from systems.learning import DropoutVGGConfig, TrainingConfig

SHAPE = (2, 16, 32)
TEMPLATE = DropoutVGGConfig(input_shape=SHAPE, channels=(4, 8), hidden=8, output_dim=2)
TRAINING = TrainingConfig(batch_size=16, max_epochs=2, patience=2, memory_format="channels_last")


def _data():
    rng = np.random.default_rng(0)
    frames = rng.random((48, *SHAPE), dtype=np.float32)
    states = np.column_stack([frames.mean(axis=(1, 2, 3)), frames[:, 0, :8].mean(axis=(1, 2))])
    return frames, states


def _fits(count: int) -> list[MemberFit]:
    factory = functools.partial(_perception_network, TEMPLATE)
    return [MemberFit(factory, TRAINING, seed=100 * m, device="cpu") for m in range(count)]


def _weights(network) -> dict[str, torch.Tensor]:
    return {name: value.clone() for name, value in network.state_dict().items()}


def _equal(a, b) -> bool:
    return all(torch.equal(a[name], b[name]) for name in a)


def test_members_fitted_in_workers_equal_one_thread_fits_here_and_are_reused(tmp_path):
    frames, states = _data()
    places = [(tmp_path / f"side_{m}.pt", f"key {m}") for m in range(2)]
    side, summaries = fit_members(_fits(2), frames, states, places, 2, 2, progress=False)
    alone = [tmp_path / f"alone_{m}.pt" for m in range(2)]
    here, _ = fit_members(_fits(2), frames, states, [(p, "k") for p in alone], 1, 1, progress=False)
    assert all(_equal(_weights(a), _weights(b)) for a, b in zip(side, here, strict=True))
    assert not _equal(_weights(side[0]), _weights(side[1]))  # their own seeds
    assert all(s["epochs_run"] == 2 for s in summaries)
    # Member 1 missing, member 0 on disk: member 1 alone gets the weights it got beside 0.
    places[1][0].unlink()
    again, _ = fit_members(_fits(2), frames, states, places, 2, 2, progress=False)
    assert all(_equal(_weights(a), _weights(b)) for a, b in zip(side, again, strict=True))


def test_a_key_that_differs_refits_and_one_process_uses_the_configured_threads(tmp_path):
    frames, states = _data()
    path = tmp_path / "member.pt"
    first, _ = fit_members(_fits(1), frames, states, [(path, "a")], 1, 1, progress=False)
    other = MemberFit(_fits(1)[0].model, TRAINING, seed=7, device="cpu")
    second, _ = fit_members([other], frames, states, [(path, "b")], 1, 1, progress=False)
    assert not _equal(_weights(first[0]), _weights(second[0]))
    assert threads_per_member(2, 2) == 1 and threads_per_member(1, 2) == 2
