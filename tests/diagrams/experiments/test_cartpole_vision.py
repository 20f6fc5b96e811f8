"""The vision pipeline: camera observation box, offline rendering, the novel-object guarantee,
the fast sampling scheme in the policy system and the vision experiment's CLI (tiny config)."""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from diagrams.disturbances import NovelObjectAppears
from diagrams.experiments.vision.frames import render_frames
from diagrams.hybrid import MakeHybridRollout
from diagrams.imitation.demonstrations import DemonstrationConfig, collect_demonstrations
from diagrams.runtime.pool import RolloutSpec, RolloutWorker
from diagrams.tasks.cartpole import CartPoleTask
from diagrams.tasks.cartpole_camera import (
    CartPoleCameraObservation,
    stack_frames,
    stack_indices,
)
from systems.control.mpc import MpcConfig
from systems.learning import (
    AuxiliaryTargetPolicy,
    BayesianMLP,
    BayesianMLPConfig,
    DropoutVGG,
    DropoutVGGConfig,
    load_checkpoint,
    mc_predict_head,
)
from systems.perception.camera import CameraObservationConfig, ImageStack
from systems.perception.novel_object import NovelObjectSpec
from systems.plants.cartpole import CartPolePlant
from systems.policy import BayesianPolicy, PolicyConfig
from systems.switch import HandBackConfig, SwitchConfig

IN_VIEW = NovelObjectSpec(shape="box", size=0.5, grey=0.1, position=np.array([0.8, -0.5, 0.5]))


def _closed_loop_observations(ticks: int, camera: CameraObservationConfig):
    """Plant under a constant force with the camera box; what a policy sees at each tick."""
    builder = DiagramBuilder()
    plant = builder.AddSystem(CartPolePlant())
    force = builder.AddSystem(ConstantVectorSource([4.0]))
    builder.Connect(force.get_output_port(), plant.get_control_input_port())
    camera = builder.AddSystem(CartPoleCameraObservation(camera))
    builder.Connect(plant.get_state_output_port(), camera.GetInputPort("state"))
    simulator = Simulator(builder.Build())
    context = simulator.get_mutable_context()
    plant.GetMyMutableContextFromRoot(context).SetContinuousState([0.1, 0.0, 2.5, 2.0])
    simulator.Initialize()
    states, observations = [], []
    for tick in range(ticks):
        # Events at t_k are handled at the start of the next step, so this is what a discrete
        # update at t_k (the policy's decision) reads.
        simulator.AdvanceTo(tick * 0.02)
        states.append(plant.get_state_output_port().Eval(plant.GetMyContextFromRoot(context)))
        observations.append(
            camera.GetOutputPort("observation").Eval(camera.GetMyContextFromRoot(context))
        )
    return np.array(states), np.array(observations)


@pytest.mark.parametrize("frames, interval", [(3, 1), (4, 2)])
def test_offline_stacks_equal_what_the_policy_sees_in_the_loop(frames, interval):
    camera = CameraObservationConfig(frames=frames, frame_interval=interval)
    states, observations = _closed_loop_observations(ticks=9, camera=camera)
    rendered = render_frames(states, camera, progress=False)
    stacks = stack_frames(rendered.frames, np.zeros(len(states), dtype=int), frames, interval)
    np.testing.assert_array_equal(stacks.reshape(len(states), -1), observations)
    # The pole moves: consecutive frames differ, so the stack carries velocity.
    assert np.abs(rendered.frames[1] - rendered.frames[0]).max() > 0.05


def test_stack_indices_restart_at_every_episode():
    indices = stack_indices(np.array([0, 0, 0, 0, 1, 1]), 3)
    np.testing.assert_array_equal(
        indices, [[0, 0, 0], [0, 0, 1], [0, 1, 2], [1, 2, 3], [4, 4, 4], [4, 4, 5]]
    )
    spaced = stack_indices(np.array([0, 0, 0, 0, 0, 1]), 3, interval=2)
    np.testing.assert_array_equal(
        spaced, [[0, 0, 0], [0, 0, 1], [0, 0, 2], [0, 1, 3], [0, 2, 4], [5, 5, 5]]
    )


def test_training_frames_contain_no_novel_object_pixels():
    demonstrations = collect_demonstrations(
        CartPoleTask(),
        DemonstrationConfig(episodes=2, duration=1.0, seed=3),
        MpcConfig(),
        progress=False,
    )
    rendered = render_frames(demonstrations.states, check_labels=True, progress=False)
    assert rendered.novel_object_pixels.shape == (len(demonstrations),)
    assert (rendered.novel_object_pixels == 0).all()
    # The check can see the object: the same states with the object in view show its label.
    shown = render_frames(demonstrations.states[:3], progress=False, novel_object=IN_VIEW)
    assert (shown.novel_object_pixels > 20).all()
    assert np.abs(shown.frames - rendered.frames[:3]).max() > 0.3


def test_render_frames_rejects_bad_states_and_needs_no_workers_to_agree():
    with pytest.raises(ValueError, match=r"states must have shape \(S, 4\)"):
        render_frames(np.zeros((3, 5)), progress=False)
    states = np.array([[0.0, 0.0, math.pi, 0.0], [0.5, 0.0, 0.3, 0.0], [-1.0, 0.0, 1.0, 0.0]])
    one = render_frames(states, progress=False, chunk=2)
    two = render_frames(states, progress=False, chunk=2, workers=2)
    np.testing.assert_array_equal(one.frames, two.frames)


def _tiny_vgg() -> DropoutVGG:
    torch.manual_seed(0)
    return DropoutVGG(DropoutVGGConfig(input_shape=(3, 32, 64), channels=(4, 8, 8), hidden=16))


def test_policy_head_sampling_matches_mc_predict_head_and_validates():
    model = _tiny_vgg()
    shape = (3, 32, 64)
    policy = BayesianPolicy(
        model, int(np.prod(shape)), PolicyConfig(num_samples=8, sampling="head"), shape
    )
    observation = np.random.default_rng(0).uniform(size=int(np.prod(shape)))
    torch.manual_seed(5)
    control, uncertainty = policy.predict(observation)
    torch.manual_seed(5)
    expected = mc_predict_head(
        model, torch.as_tensor(observation, dtype=torch.float32).reshape(1, *shape), 8
    )
    assert control == pytest.approx(min(max(float(expected.mean[0, 0]), -10.0), 10.0), rel=1e-5)
    assert uncertainty[0] == pytest.approx(float(expected.total[0, 0]), rel=1e-5)
    with pytest.raises(ValueError, match="PolicyConfig.sampling"):
        PolicyConfig(sampling="fastest").validate()
    mlp = BayesianMLP(config=BayesianMLPConfig(input_dim=5, output_dim=1, hidden_sizes=(8,)))
    with pytest.raises(ValueError, match="'head' needs a model with a convolutional trunk"):
        BayesianPolicy(mlp, 5, PolicyConfig(sampling="head"))


def test_vision_loop_runs_with_a_novel_object_and_never_sends_nonfinite_force():
    shape = CameraObservationConfig().observation_shape
    rollout = MakeHybridRollout(
        CartPoleTask(),
        _tiny_vgg(),
        PolicyConfig(num_samples=4, sampling="head"),
        observation=CartPoleCameraObservation(),
        observation_shape=shape,
    )
    result = rollout.run(
        np.array([0.0, 0.0, math.pi, 0.0]),
        0.6,
        threshold=math.inf,
        disturbance=NovelObjectAppears(0.3, IN_VIEW),
    )
    assert np.isfinite(result.logs["control"]).all()
    assert np.isfinite(result.logs["uncertainty"]).all()
    # In the same hybrid diagram the object is out of view before t' and in view after.
    simulator = rollout.loop.create_simulator(np.array([0.0, 0.0, math.pi, 0.0]), initialize=False)
    context = simulator.get_mutable_context()
    camera = rollout.loop.observation
    camera.configure_novel_object(context, IN_VIEW, 0.3)
    simulator.Initialize()
    simulator.AdvanceTo(0.28)
    assert camera.novel_object_pixels(context) == 0
    simulator.AdvanceTo(0.32)
    assert camera.novel_object_pixels(context) > 20


def test_the_camera_stops_rendering_once_the_expert_has_taken_over_for_good(monkeypatch):
    formed = []
    original = ImageStack._frame
    monkeypatch.setattr(
        ImageStack, "_frame", lambda self, context: formed.append(1) or original(self, context)
    )
    logs, renders = {}, {}
    # A hand-back whose level is never reached drives exactly as the latched switch, but it
    # keeps the observation enabled (its learner may need a fresh stack again).
    for name, hand_back in (("latched", None), ("never calm", HandBackConfig(margin=0.0))):
        rollout = MakeHybridRollout(
            CartPoleTask(),
            _tiny_vgg(),
            PolicyConfig(num_samples=4, sampling="head"),
            switch=SwitchConfig(hand_back=hand_back),
            observation=CartPoleCameraObservation(with_novel_object=False),
            observation_shape=CameraObservationConfig().observation_shape,
        )
        formed.clear()
        result = rollout.run(np.array([0.0, 0.0, math.pi, 0.0]), 0.6, threshold=0.0, arm_time=0.2)
        logs[name], renders[name] = result.logs, len(formed)
    assert np.array_equal(logs["latched"]["control"], logs["never calm"]["control"])
    assert np.array_equal(logs["latched"]["state"], logs["never calm"]["state"])
    assert renders["latched"] <= 12 < 30 <= renders["never calm"]  # 0.2 s of 0.6 s at 50 Hz


def test_the_frames_a_rollout_logs_are_the_renders_of_its_logged_states():
    camera = CameraObservationConfig()
    rollout = MakeHybridRollout(
        CartPoleTask(),
        _tiny_vgg(),
        PolicyConfig(num_samples=4, sampling="head"),
        observation=CartPoleCameraObservation(camera, with_novel_object=False),
        observation_shape=camera.observation_shape,
        log_frames=True,
    )
    outcome = RolloutWorker(lambda: rollout)(
        RolloutSpec(math.inf, (0,), None, (0.1, 0.2), 0.3, probes=("trajectory", "frames"))
    )
    states = outcome.probes["trajectory"]["states"]
    frames = outcome.probes["frames"].reshape(-1, *camera.frame_shape)
    assert frames.dtype == np.float32 and len(frames) == len(states) == 15
    rendered = render_frames(states, camera, progress=False).frames
    np.testing.assert_array_equal(frames, rendered)
    assert np.abs(frames[-1] - frames[0]).max() > 0.05  # the pole swung: not one frame
    mlp = BayesianMLP(config=BayesianMLPConfig(input_dim=5, output_dim=1, hidden_sizes=(8,)))
    with pytest.raises(ValueError, match="log_frames"):
        RolloutWorker(lambda: MakeHybridRollout(CartPoleTask(), mlp))(
            RolloutSpec(math.inf, (0,), None, (0.05, 0.08), 0.1, probes=("frames",))
        )


def test_a_novel_object_needs_a_camera_observation():
    mlp = BayesianMLP(config=BayesianMLPConfig(input_dim=5, output_dim=1, hidden_sizes=(8,)))
    with pytest.raises(ValueError, match="needs an observation box that renders one"):
        MakeHybridRollout(CartPoleTask(), mlp).run(
            np.zeros(4), 0.1, disturbance=NovelObjectAppears(0.05, IN_VIEW)
        )


def _run_vision_cli(tmp_path, name: str):
    """Runs the vision CLI on the shipped config ``name``; returns its output and metrics."""
    from diagrams.experiments import cartpole_vision

    output = tmp_path / "out"
    cartpole_vision.main(["--config_name", name, "--output", str(output), "--quiet"])
    return output, json.loads((output / "metrics.json").read_text())


def test_cartpole_vision_cli_writes_the_contracted_outputs(tmp_path):
    output, metrics = _run_vision_cli(tmp_path, "tiny_end_to_end")
    assert metrics["training_frames_with_object"] == 0
    assert metrics["training_frames"] == 3 * 100 + 100
    # One DAgger round: 2 learner episodes of 0.5 s (25 ticks each, or fewer off the rail),
    # labelled by the expert and added to the 75 demonstration frames (every fourth tick).
    (dagger_round,) = metrics["dagger"]
    assert 0 < dagger_round["states_added"] <= 2 * 25
    assert (
        dagger_round["training_samples"] == 300 // 2 + dagger_round["states_added"]
    )  # every other tick
    assert 0.0 <= dagger_round["learner_success_rate_before_refit"] <= 1.0
    assert (output / "policy_dagger_0.pt").exists()
    visits = np.load(output / "dagger_round_0.npz")  # the end-to-end refit learns the labels
    assert visits["labels"].shape == (dagger_round["states_added"],)
    # Fitted on the force and the state beside it (auxiliary_state), driven by the force alone.
    policy, _ = load_checkpoint(output / "policy.pt")
    assert isinstance(policy, AuxiliaryTargetPolicy)
    assert policy.output_dim == 1 and policy.network.output_dim == 1 + 5
    # Closed-loop selection: the fit's epochs (snapshots every 2, and the best NLL) compete on
    # 2 learner-alone runs; the refit also against the network it started from (epoch 0).
    selection = metrics["training"]["selection"]
    epochs = [row["epoch"] for row in selection["candidates"]]
    assert metrics["training"]["best_epoch"] in epochs and 2 in epochs
    assert selection["chosen_epoch"] in epochs
    assert all(0.0 <= row["learner_success_rate"] <= 1.0 for row in selection["candidates"])
    refit = dagger_round["training"]["selection"]
    assert 0 in [row["epoch"] for row in refit["candidates"]]
    assert not [p for p in output.iterdir() if "candidate" in p.name]
    assert set(metrics["uncertainty_separation"]) == {"full", "head"}
    assert 0.0 <= metrics["fast_scheme_auroc_gap"] <= 1.0
    for values in metrics["uncertainty_separation"].values():
        assert 0.0 <= values["auroc"] <= 1.0
    arms = metrics["scenario"]["arms"]
    assert {"learned", "learner_only", "expert_only", "grid", "sweep_best"} <= set(arms)
    for name in ("learned", "learner_only", "expert_only", "sweep_best"):
        assert 0.0 <= arms[name]["success_rate"] <= 1.0
        assert 0.0 <= arms[name]["learner_share"] <= 1.0
    assert arms["expert_only"]["learner_share"] == 0.0
    size = metrics["uncertainty_vs_object_size"]
    assert len(size["sizes_m"]) == 2
    for name in (
        "cem_vision.png",
        "uncertainty_vs_size.png",
        "uncertainty_auroc.png",
        "frames.png",
    ):
        assert (output / name).stat().st_size > 5_000
    report = (output / "report.md").read_text()
    assert "Partially observable cart-pole" in report
    assert "Weights kept: behaviour cloning: epoch" in report and "DAgger round 0" in report
    timings = json.loads((output / "timings.json").read_text())
    assert timings["decision_ms"]["head"] > 0
    assert not [p for p in output.iterdir() if p.name.startswith(".")]


def test_perception_learner_runs_the_whole_job(tmp_path, monkeypatch):
    # The default learner: a DropoutVGG perception fitted on the states of the rendered
    # frames, a Bayesian MLP controller on the expert's force, one perception DAgger round.
    from systems.learning import PerceptionControlPolicy, PerceptionEnsemble, load_checkpoint

    output, metrics = _run_vision_cli(tmp_path, "tiny")
    assert metrics["training"]["learner"] == "perception"
    assert metrics["training"]["perception"]["best_epoch"] == 1
    (round_0,) = metrics["dagger"]
    # 2 learner episodes of 0.5 s (25 ticks each, or fewer off the rail), frames kept; the refit
    # trains on them and as many of the 150 demonstration frames (every other tick), with
    # their states as targets (dagger_replay 1).
    assert 0 < round_0["states_added"] <= 2 * 25
    assert round_0["training_samples"] == 2 * round_0["states_added"]
    # Its targets are the visited states: the expert labels none of them.
    assert "labels" not in np.load(output / "perception_round_0.npz").files
    assert metrics["training_frames_with_object"] == 0
    model, _ = load_checkpoint(output / "policy.pt")
    assert isinstance(model, PerceptionControlPolicy)
    assert isinstance(model.perception, PerceptionEnsemble) and len(model.perception) == 2
    assert model.input_shape == (4, 32, 64) and model.output_dim == 1
    assert metrics["training"]["ensemble_size"] == 2
    assert len(metrics["training"]["perception"]["members"]) == 2
    # Where the time went, by stage: each member's fit, each round's drive and refit.
    stages = json.loads((output / "timings.json").read_text())["stages"]
    assert stages["training/perception/members"]["calls"] == 1  # both members at once
    assert stages["training/dagger/round/drive"]["calls"] == 1
    # The refit stacks the frames the round's rollouts rendered: it renders none again.
    assert stages["training/dagger/round/refit/stack"]["calls"] == 1
    assert not any("refit/render" in path for path in stages)
    assert np.load(output / "perception_round_0.npz")["frames"].shape == (
        round_0["states_added"],
        32 * 64,
    )
    assert stages["training/dagger/round/refit/members"]["calls"] == 1
    for name in ("frames/render", "threshold_study/cem", "threshold_study/arms", "deployable"):
        assert stages[name]["seconds"] > 0
    top = [entry["share"] for path, entry in stages.items() if "/" not in path]
    assert sum(top) == pytest.approx(1.0)
    assert "Where the wall time went" in (output / "report.md").read_text()
    assert len(round_0["training"]["members"]) == 2
    for name in (
        "perception.pt",
        "perception_member_1.pt",
        "controller.pt",
        "perception_round_0.pt",
        "perception_round_0_member_1.pt",
        "report.md",
    ):
        assert (output / name).exists()
    # The switch reads the trunk features' novelty, fitted after the round on every training
    # stack (150 demonstration stacks and the round's visits): traces and the CEM start use the
    # same signal, so every AUROC is of that signal.
    assert model.novelty is not None and model.novelty.dims == 8
    novelty = metrics["training"]["novelty"]
    assert novelty["rows"] == 150 + round_0["states_added"]
    assert novelty["feature_dim"] == model.features(torch.zeros(1, 4, 32, 64)).shape[1]
    assert metrics["switching_uncertainty"] == "trunk feature novelty [training mean]"
    assert metrics["initial_distribution"]["mu0"] > 0
    assert 0.0 <= metrics["learner_alone_success_rate"] <= 1.0
    assert set(metrics["uncertainty_separation"]) == {"mean"}  # one scheme unless compared
    assert "fast_scheme_auroc_gap" not in metrics
    assert not [p for p in output.iterdir() if p.name.startswith(".")]
    _check_rounds_drive_without_expert_labels(output, tmp_path, monkeypatch)
    # The deployable switch: learned over the object and a mass change, the peers beside it.
    from diagrams.algorithms.rules import arm_names
    from diagrams.experiments.vision.learners import VISION_LOOPS

    deployable = metrics["deployable"]
    assert deployable["family_order"] == ["novel object", "cart_mass=0.1"]
    assert deployable["mixture"] == [
        {"label": "novel object", "weight": 1.0, "values": {}, "novel_object": True}
    ]
    for label, family in deployable["families"].items():
        assert set(family["arms"]) == set(arm_names(loops=VISION_LOOPS)), label
        assert family["arms"]["deployable"]["loop"] == "surprise"
        assert family["arms"]["expert_only"]["learner_share"] == 0.0
        assert family["arms"]["paper_cem"]["threshold"] == metrics["scenario"]["learned_threshold"]
    assert deployable["families"]["novel object"]["paper_threshold_is_its_own"]
    assert not deployable["families"]["cart_mass=0.1"]["paper_threshold_is_its_own"]
    assert set(deployable["detection"]) == {"novel object", "cart_mass=0.1"}
    assert (output / "deployable.png").stat().st_size > 5_000
    assert "mixture CEM, certified (ours)" in (output / "report.md").read_text()


def _check_rounds_drive_without_expert_labels(output, tmp_path, monkeypatch):
    """The perception's refit learns the visited states: its rounds must not spend a label
    solve per visited state (the end-to-end learner's must, and do: labels are saved)."""
    from diagrams.algorithms.dagger import learner_visits
    from diagrams.experiments.vision.config import CartPoleVisionConfig
    from diagrams.experiments.vision.learners import rollout_factory, rounds_of
    from diagrams.runtime.cli import load_config
    from systems.control.mpc import DdpMpcController

    scenarios = Path(__file__).parents[3] / "diagrams" / "scenarios" / "cartpole_vision.yaml"
    config = load_config(CartPoleVisionConfig, str(scenarios), "tiny", "")
    config.output_dir = str(output)
    rounds = dataclasses.replace(rounds_of(config), episodes=1, duration=0.2, reuse=False)
    assert not rounds.expert_labels

    def no_labels(self, states):
        raise AssertionError("the expert labelled a perception round's visits")

    monkeypatch.setattr(DdpMpcController, "label_states", no_labels)
    visits = learner_visits(
        rounds, rollout_factory(config), output / "policy.pt", 5, tmp_path / "r.npz", "k"
    )
    assert len(visits["states"]) > 0 and "labels" not in visits
    labelled = dataclasses.replace(rounds, expert_labels=True)
    with pytest.raises(AssertionError, match="labelled"):
        learner_visits(
            labelled, rollout_factory(config), output / "policy.pt", 5, tmp_path / "s.npz", "k"
        )
