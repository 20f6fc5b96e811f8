"""Property tests of every job's config: a value of the wrong type, a NaN, an out-of-range
count or seed, or an unknown key anywhere in the tree gives an error that names the field,
raised by the config loader or a ``validate()``, never from inside numpy, torch or Drake's
systems."""

import dataclasses
import traceback

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydrake.systems.analysis import SimulatorConfig

from diagrams.experiments.cartpole_state import CartPoleStateConfig
from diagrams.experiments.drive_expert import DriveExpertConfig
from diagrams.experiments.expert_recovery import ExpertRecoveryConfig
from diagrams.experiments.imitation import ImitationJobConfig
from diagrams.experiments.swingup import SwingUpConfig
from diagrams.experiments.vision.config import CartPoleVisionConfig
from diagrams.runtime.cli import load_config

JOBS = {
    "cartpole_state": CartPoleStateConfig,
    "cartpole_vision": CartPoleVisionConfig,
    "drive_expert": DriveExpertConfig,
    "expert_recovery": ExpertRecoveryConfig,
    "imitation": ImitationJobConfig,
    "swingup": SwingUpConfig,
}


def _fields(node) -> list[tuple[str, object]]:
    if isinstance(node, SimulatorConfig):
        return [(name, getattr(node, name)) for name in ("max_step_size", "accuracy")]
    if dataclasses.is_dataclass(node):
        return [(f.name, getattr(node, f.name)) for f in dataclasses.fields(node)]
    if isinstance(node, dict) and node and all(dataclasses.is_dataclass(v) for v in node.values()):
        return list(node.items())  # e.g. the recovery job's experts by name
    return []


def _tree(node, path=()):
    """``(leaves, nodes)``: every scalar or list field's ``(path, default)``, and the path of
    every config node (where an unknown key can go)."""
    leaves, nodes = [], [path]
    for name, value in _fields(node):
        if _fields(value):
            more_leaves, more_nodes = _tree(value, (*path, name))
            leaves += more_leaves
            nodes += more_nodes
        elif isinstance(value, bool | int | float | str | list):
            leaves.append(((*path, name), value))
    return leaves, nodes


TREES = {job: _tree(schema()) for job, schema in JOBS.items()}


def _bad_values(default) -> st.SearchStrategy:
    """Values no field of ``default``'s kind accepts."""
    wrong = [{"a": 1}]
    if isinstance(default, bool):
        return st.sampled_from([*wrong, "sometimes", [True]])
    if isinstance(default, int):
        return st.sampled_from([*wrong, "many", [1], 2.5, float("nan")])
    if isinstance(default, float):
        return st.sampled_from([*wrong, "large", [1.0], float("nan")])
    if isinstance(default, str):
        return st.sampled_from([*wrong, [default]])
    if default and all(isinstance(v, int | float) and not isinstance(v, bool) for v in default):
        return st.sampled_from(
            [*wrong, "three", ["a"] * len(default), [float("nan")] * len(default)]
        )
    return st.sampled_from([*wrong, "three"])


def _nested(path, value):
    for name in reversed(path):
        value = {name: value}
    return value


def _load_and_validate(schema, data: dict):
    text = yaml.safe_dump(data, default_flow_style=True)
    config = load_config(schema, text=text)
    config.validate()


FOREIGN = ("/numpy/", "/torch/", "/pydrake/systems/")


def _check_error(error: BaseException, name: str) -> None:
    assert isinstance(error, ValueError | RuntimeError | TypeError), repr(error)
    assert name in str(error), f"the error does not name {name!r}: {error}"
    innermost = traceback.extract_tb(error.__traceback__)[-1].filename
    assert not any(part in innermost for part in FOREIGN), f"raised inside {innermost}"


@settings(
    max_examples=300, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
@given(data=st.data())
def test_a_bad_value_anywhere_is_an_error_naming_its_field(data):
    job = data.draw(st.sampled_from(sorted(JOBS)), label="job")
    path, default = data.draw(st.sampled_from(TREES[job][0]), label="field")
    bad = data.draw(_bad_values(default), label="value")
    with pytest.raises(Exception) as caught:
        _load_and_validate(JOBS[job], _nested(path, bad))
    _check_error(caught.value, path[-1])


@settings(max_examples=100, deadline=None, derandomize=True)
@given(data=st.data())
def test_an_unknown_key_anywhere_is_an_error_naming_it(data):
    job = data.draw(st.sampled_from(sorted(JOBS)), label="job")
    path = data.draw(st.sampled_from(TREES[job][1]), label="node")
    key = data.draw(st.from_regex(r"\Aextra_[a-z]{1,8}\Z"), label="key")
    with pytest.raises(Exception) as caught:
        _load_and_validate(JOBS[job], _nested(path, {key: 1}))
    _check_error(caught.value, key)


SEEDS_AND_COUNTS = [
    (job, path)
    for job, (leaves, _) in TREES.items()
    for path, default in leaves
    if isinstance(default, int)
    and not isinstance(default, bool)
    and (path[-1] in ("seed", "workers") or path[-1].endswith(("_seed", "_threads")))
]


@pytest.mark.parametrize(
    "job, path", SEEDS_AND_COUNTS, ids=lambda v: ".".join(v) if isinstance(v, tuple) else v
)
def test_a_negative_seed_or_worker_count_is_refused_by_name(job, path):
    with pytest.raises(ValueError) as caught:
        _load_and_validate(JOBS[job], _nested(path, -1))
    _check_error(caught.value, path[-1])


def test_the_trees_cover_every_job_deeply():
    assert all(len(leaves) > 20 for leaves, _ in TREES.values())
    assert len(SEEDS_AND_COUNTS) > 20
    simulators = [p for leaves, _ in TREES.values() for p, _ in leaves if "max_step_size" in p]
    assert len(simulators) >= 4  # the Drake SimulatorConfigs are in the trees
