"""The artifact cache: a key changes with every setting it names, a file is reused only under
its own key, and a stale one is recomputed."""

import numpy as np
import pytest
import torch

from diagrams.algorithms.cem import CemConfig
from diagrams.runtime import cache
from diagrams.runtime.cache import ArtifactCache, settings_key
from systems.learning import BayesianMLP


def test_the_key_changes_with_any_nested_setting_and_only_then():
    base = settings_key(cem=CemConfig(), seed=0)
    assert settings_key(seed=0, cem=CemConfig()) == base  # the order of the parts is not a setting
    assert settings_key(cem=CemConfig(), seed=1) != base
    assert settings_key(cem=CemConfig(disturbance_time_range=[0.2, 0.9]), seed=0) != base
    assert settings_key(other=CemConfig(), seed=0) != base  # the part's name counts


class Counting:
    """Computes arrays from a value and counts the calls."""

    def __init__(self, value: float) -> None:
        self.value, self.calls = value, 0

    def __call__(self) -> dict:
        self.calls += 1
        return {"x": np.full(3, self.value)}


def test_arrays_are_reused_under_their_key_and_recomputed_under_another(tmp_path):
    path, cache = tmp_path / "a.npz", ArtifactCache()
    first = Counting(1.0)
    np.testing.assert_array_equal(cache.arrays(path, "k1", first)["x"], [1.0, 1.0, 1.0])
    np.testing.assert_array_equal(cache.arrays(path, "k1", first)["x"], [1.0, 1.0, 1.0])
    assert first.calls == 1
    second = Counting(2.0)
    np.testing.assert_array_equal(cache.arrays(path, "k2", second)["x"], [2.0, 2.0, 2.0])
    assert second.calls == 1
    # The file now holds k2's arrays: k1 is stale and is computed again.
    assert cache.arrays(path, "k1", first)["x"][0] == 1.0 and first.calls == 2
    never = Counting(3.0)
    ArtifactCache(reuse=False).arrays(path, "k1", never)
    assert never.calls == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz"]  # nothing half-written


def test_checkpoints_are_reused_under_their_key(tmp_path):
    path, cache, calls = tmp_path / "m.pt", ArtifactCache(), []

    def fit():
        calls.append(1)
        torch.manual_seed(len(calls))
        return BayesianMLP(3, 1, hidden_sizes=(4,)), {"summary": {"fit": len(calls)}}

    model, extra = cache.checkpoint(path, "k", fit)
    again, extra_again = cache.checkpoint(path, "k", fit)
    assert len(calls) == 1 and extra_again["summary"] == {"fit": 1}
    for a, b in zip(model.state_dict().values(), again.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    _, other = cache.checkpoint(path, "other", fit)
    assert len(calls) == 2 and other["summary"] == {"fit": 2}


@pytest.mark.parametrize("value", [0.0, 1.5])
def test_the_key_is_stored_with_the_arrays(tmp_path, value):
    path = tmp_path / "a.npz"
    ArtifactCache().arrays(path, f"key {value}", Counting(value))
    with np.load(path) as data:
        assert str(data["cache_key"]) == f"key {value}"


def test_the_key_covers_the_project_source(monkeypatch):
    key = cache.settings_key(config=CemConfig())
    assert cache.source_digest() == cache.source_digest()  # stable within a process
    monkeypatch.setattr(cache, "source_digest", lambda: "0" * 64)  # other code
    assert cache.settings_key(config=CemConfig()) != key


def test_the_source_digest_reads_every_module(tmp_path, monkeypatch):
    for package in ("systems", "diagrams"):
        (tmp_path / package / "sub").mkdir(parents=True)
        (tmp_path / package / "sub" / "module.py").write_text("x = 1\n")
    monkeypatch.setattr(cache, "Path", lambda _: tmp_path / "diagrams" / "study" / "cache.py")
    cache.source_digest.cache_clear()
    before = cache.source_digest()
    (tmp_path / "systems" / "sub" / "module.py").write_text("x = 2\n")
    cache.source_digest.cache_clear()
    assert cache.source_digest() != before
    cache.source_digest.cache_clear()
