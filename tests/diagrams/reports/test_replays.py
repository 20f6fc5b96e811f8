"""Meshcat replays: the rerun is the rollout the pool scored, the driver shell turns from the
learner's colour to the expert's at the hand-over tick, and a novel object is in the scene."""

import base64
import math
import re

import numpy as np
import pytest
from pydrake.geometry import Meshcat, Role

from diagrams.disturbances import NovelObjectAppears, parameter_change
from diagrams.experiments.cartpole_state import (
    CartPoleStateConfig,
    assemble_rollout,
)
from diagrams.reports.replays import _scene, replay_section, write_replay
from diagrams.runtime.cli import load_config, scenarios_file
from diagrams.runtime.pool import RolloutSpec, RolloutWorker
from diagrams.tasks.cartpole import CartPoleTask
from systems.perception.novel_object import NovelObjectSpec

msgpack = pytest.importorskip("msgpack")  # comes with the cluster extra (ray)


@pytest.fixture(scope="module")
def rollout():
    from systems.learning import BayesianMLP

    config = load_config(CartPoleStateConfig, scenarios_file("cartpole_state"), "tiny")
    config.validate()
    network = BayesianMLP(5, 1, hidden_sizes=(8, 8)).eval()
    return assemble_rollout(config, network)


@pytest.fixture(scope="module")
def meshcat():
    return Meshcat()


def _driver_tracks(html: str) -> dict[str, list[bool]]:
    """The animation's ``visible`` keys of the driver shell, by child, from the HTML."""
    for encoded in re.findall(r'base64,([A-Za-z0-9+/=]+)"', html):
        data = base64.b64decode(encoded)
        if b"set_animation" not in data[:40]:
            continue
        command = msgpack.unpackb(data, raw=False, strict_map_key=False)
        return {
            animation["path"].rsplit("/", 1)[-1]: [
                key["value"] for key in animation["clip"]["tracks"][0]["keys"]
            ]
            for animation in command["animations"]
            if animation["path"] in ("/driver/learner", "/driver/expert")
        }
    raise AssertionError("no animation in the replay")


def _spec(threshold: float) -> RolloutSpec:
    return RolloutSpec(threshold, (3, 1), parameter_change("cart_mass", 0.3, True), (0.3, 0.5), 1.0)


def test_the_shell_turns_to_the_experts_colour_at_the_hand_over(rollout, meshcat, tmp_path):
    replay = write_replay(rollout, _spec(0.0), tmp_path / "r.html", "handover", "", meshcat=meshcat)
    outcome = RolloutWorker(lambda: rollout)(_spec(0.0))
    assert replay.handover_time == outcome.handover_delay + outcome.disturbance_time
    assert replay.success == outcome.success  # the rerun is the rollout the pool scored
    tracks = _driver_tracks((tmp_path / "r.html").read_text())
    handover_tick = int(round(replay.handover_time / rollout.period))
    expert = tracks["expert"]
    assert not any(expert[:handover_tick]) and all(expert[handover_tick:])
    assert tracks["learner"] == [not e for e in expert]
    assert len(expert) == int(round(1.0 / rollout.period))


def test_the_learner_alone_keeps_the_learners_colour(rollout, meshcat, tmp_path):
    replay = write_replay(
        rollout, _spec(math.inf), tmp_path / "r.html", "alone", "", meshcat=meshcat
    )
    assert math.isnan(replay.handover_time) or math.isinf(replay.handover_time)
    tracks = _driver_tracks((tmp_path / "r.html").read_text())
    assert not any(tracks["expert"]) and all(tracks["learner"])
    assert "the learner drives throughout" in replay_section([replay])


def test_the_novel_object_is_in_the_replay_scene(meshcat):
    meshcat.Delete()
    spec = NovelObjectSpec("box", 0.3, 0.2, np.array([0.5, 0.0, 0.4]))
    diagram, context, _ = _scene(
        CartPoleTask(), meshcat, NovelObjectAppears(0.5, spec), Role.kPerception
    )
    diagram.ForcedPublish(context)
    names = ("novel_object", "cart", "pole")
    assert [n for n in names if meshcat.HasPath(f"/drake/visualizer/{n}")] == list(names)


def _outcome(threshold: float, success: bool, delay: float):
    from diagrams.runtime.pool import RolloutOutcome

    return RolloutOutcome(threshold, 0.0, success, 0.5, 0.4, delay, 0.0)


def test_the_representative_trials_are_a_hand_over_a_learner_failure_and_the_expert():
    from diagrams.reports.replays import representative_specs

    outcomes = {
        "learned": [
            _outcome(2.0, True, math.nan),
            _outcome(2.0, False, 0.1),
            _outcome(2.0, True, 0.2),
        ],
        "learner_only": [_outcome(math.inf, True, math.nan), _outcome(math.inf, False, math.nan)],
        "expert_only": [_outcome(0.0, True, -0.4)] * 3,
    }
    chosen = representative_specs(outcomes, 11, None, (0.2, 0.6), 2.0)
    (_, handover_caption, handover), (_, _, alone), (_, _, expert) = chosen
    assert handover.seed_words[-1] == 2 and handover.threshold == 2.0  # hands over and succeeds
    assert "hands over" in handover_caption
    assert alone.seed_words[-1] == 1 and alone.threshold == math.inf  # the learner's failure
    assert expert.seed_words == handover.seed_words and expert.armed_from_start
    assert handover.seed_words[0] == 11 and handover.duration == 2.0


def test_an_expert_alone_replay_shows_the_expert_at_every_tick(meshcat, tmp_path):
    from diagrams.algorithms.expert_trials import make_expert_rollout
    from systems.control.mpc import MpcConfig

    expert = make_expert_rollout(CartPoleTask(), MpcConfig(horizon=20))
    path = tmp_path / "expert.html"
    replay = write_replay(expert, _spec(0.0), path, "expert", "", meshcat=meshcat)
    tracks = _driver_tracks(path.read_text())
    assert all(tracks["expert"]) and not any(tracks["learner"])
    assert len(tracks["expert"]) == int(round(1.0 / expert.period)) and replay.handover_time == 0.0
