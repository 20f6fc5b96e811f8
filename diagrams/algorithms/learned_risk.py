"""Training the peers' learned switching signals (``systems.learned_risk``) on the job's own
rollouts: ThriftyDAgger's risk of failing and SafeDAgger's discrepancy classifier.

``learner_visits`` runs the learner alone on seeded trials of the study's mixture and keeps
what it visited (the ``trajectory`` probe, or ``relabel`` with the expert's labels);
``fit_classifier`` fits a small network to soft labels with the binary cross-entropy and
returns its pass as a ``MeanNetwork``; ``save_signal`` and ``load_signal`` keep a trained signal
(its network and levels) in the job's output folder, where the workers' loops read it.
"""

import dataclasses
import math
from pathlib import Path

import numpy as np
import torch

from diagrams.algorithms.certification import Trials, run_trials
from diagrams.runtime.pool import RolloutPool
from systems.atomic import atomic_path
from systems.learned_risk import risk_features
from systems.learning.mean_network import MeanNetwork
from systems.learning.models.mlp import BayesianMLP


def learner_visits(
    pool: RolloutPool, trials: Trials, seeds: list[tuple], probes=("trajectory",)
) -> list:
    """Learner-alone outcomes of ``trials`` under ``seeds`` with the ``probes``' data."""
    probes = (probes,) if isinstance(probes, str) else tuple(probes)
    return run_trials(pool, trials, math.inf, seeds, probes=probes)


def failure_labels(times: np.ndarray, failed: bool, discount: float, period: float) -> np.ndarray:
    """Each visited tick's discounted chance of failing: ``discount ** (ticks to the end)`` on a
    failed episode (it failed at its last tick), 0 on a successful one: the Monte-Carlo target
    of ThriftyDAgger's risk Q."""
    if not failed:
        return np.zeros_like(times)
    ticks = np.round((times[-1] - times) / period)
    return discount**ticks


def fit_classifier(
    features: np.ndarray, labels: np.ndarray, seed: int, epochs: int = 60, width: int = 64
) -> MeanNetwork:
    """A two-layer network whose first output is the logit of ``labels`` (in [0, 1]), fitted
    with Adam on the binary cross-entropy; inputs standardised. Deterministic for ``seed``."""
    x = np.asarray(features, dtype=np.float32)
    y = np.asarray(labels, dtype=np.float32)
    mean, std = x.mean(axis=0), x.std(axis=0) + 1e-6
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        network = BayesianMLP(x.shape[1], 1, hidden_sizes=(width, width), init_dropout_p=1e-3)
        inputs = torch.as_tensor((x - mean) / std)
        targets = torch.as_tensor(y)[:, None]
        optimiser = torch.optim.Adam(network.parameters(), lr=3e-3)
        generator = torch.Generator().manual_seed(seed)
        for _ in range(epochs):
            order = torch.randperm(len(inputs), generator=generator)
            for batch in order.split(512):
                logit, _ = network(inputs[batch])
                loss = torch.nn.functional.binary_cross_entropy_with_logits(logit, targets[batch])
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
    network.eval()
    for layer in [*network.hidden, network.output]:
        layer.sample = False
    read = MeanNetwork.from_model(network)
    return dataclasses.replace(read, input_mean=mean.astype(float), input_std=std.astype(float))


def visit_features(outcomes: list, duration: float, probe: str = "trajectory") -> tuple:
    """``(features, times, states, successes)``, one entry per outcome's visits."""
    features, times, states, successes = [], [], [], []
    for outcome in outcomes:
        visit = outcome.probes[probe]
        angles = tuple(int(i) for i in visit["angles"])
        features.append(risk_features(visit["states"], visit["times"], duration, angles))
        times.append(visit["times"])
        states.append(visit["states"])
        successes.append(outcome.success)
    return features, times, states, successes


def save_signal(path: Path, network: MeanNetwork, **levels: float) -> None:
    """Writes ``network`` and its levels (e.g. ``risk_scale``) to ``path`` (npz, atomically)."""
    arrays = {
        field.name: np.asarray(getattr(network, field.name))
        for field in dataclasses.fields(network)
    }
    with atomic_path(path) as temporary:
        with open(temporary, "wb") as handle:
            np.savez(handle, **arrays, **{f"level_{k}": np.array(v) for k, v in levels.items()})


def load_signal(path: Path) -> tuple[MeanNetwork, dict[str, float]]:
    """``save_signal``'s network and levels."""
    with np.load(path) as data:
        fields = {f.name: data[f.name] for f in dataclasses.fields(MeanNetwork)}
        fields["activation"] = int(fields["activation"])
        levels = {k[len("level_") :]: float(data[k]) for k in data.files if k.startswith("level_")}
    return MeanNetwork(**fields), levels
