"""The partially observable cart-pole experiment of the paper, end to end, from camera images.

Only the observation, the network and the disturbance differ from the fully observable job
(``diagrams.experiments.cartpole_state``), whose CEM and evaluation code this reuses:

* observation: ``CartPoleCameraObservation`` renders the cart-pole (``RenderEngineVtk``, EGL)
  and stacks the last grayscale frames; the learner never sees the state, the expert does;
* network: ``DropoutVGG`` (spatial concrete dropout in the conv blocks, a concrete-dropout
  head, split mean / log-variance output). By default (``learner = "perception"``) it is the
  perception of a ``PerceptionControlPolicy``: a deep ensemble of them (``PerceptionEnsemble``)
  learns the state each rendered frame stack shows (the faithful heteroscedastic loss), a
  Bayesian MLP controller learns the expert's force from the state, and perception DAgger
  rounds refit every member on the frames the learner itself visits
  (``PerceptionLearnerConfig``); the switch compares the epistemic variance of the state
  estimate (``PolicyConfig.uncertainty_of = "state"``). ``"end_to_end"`` clones the expert's
  force straight from the frames with the paper's heteroscedastic loss, then
  expert-relabelled DAgger rounds refit it;
* disturbance: at ``t'`` a never-seen object (shape, size, grey level, position drawn from
  ``NovelObjectConfig``) appears in the camera's view, with a perception role only.

Pipeline: expert demonstrations (the same DART runs as the state-based job) -> each recorded
state rendered by the same camera diagram and stacked as ``ImageStack`` stacks in the loop
(the label images prove no training frame shows the object) -> the learner's training (and its
DAgger rounds, whose frames are checked the same way) -> learner
alone without objects -> uncertainty before vs after the object appears (AUROC) for full MC and
the fast head-only scheme -> CEM threshold -> the arms on 100 fresh trials -> mean uncertainty
against object size.

Writes ``results/cartpole_vision/``: ``metrics.json``, ``report.md``, ``timings.json``,
``cem_vision.png`` (the paper's four panels), ``uncertainty_vs_size.png``,
``uncertainty_auroc.png``, ``frames.png`` (what the network sees), the checkpoints.

Run ``safe-mpc-cartpole-vision [--config FILE] [--workers N] [--output DIR]``.
"""

import copy
import dataclasses
import functools
import io
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed

from diagrams.builders import SimulationConfig
from diagrams.disturbances import NovelObjectFamily
from diagrams.hybrid import MakeHybridRollout
from diagrams.study.cem import CemConfig
from diagrams.study.cli import experiment_cli
from diagrams.study.cloning import (
    demonstrations_stage,
    predict_in_chunks,
    prediction_metrics,
    training_summary,
)
from diagrams.study.demonstrations import DemonstrationConfig
from diagrams.study.outputs import (
    atomic_path,
    save_figure,
    without_keys,
    write_json,
    write_text,
)
from diagrams.study.pool import RolloutOutcome, RolloutPool, RolloutSpec, rollout_draws
from diagrams.study.statistics import auroc
from diagrams.study.threshold import (
    Scenario,
    ThresholdEvaluationConfig,
    evaluate_thresholds,
    plot_scenario,
    start_and_sweep,
    study_scenario,
    success_count,
)
from diagrams.tasks.cartpole import CartPoleTask, state_to_observation
from diagrams.tasks.cartpole_camera import render_frames, stack_frames
from systems.control.mpc import MpcConfig
from systems.learning import (
    BayesianMLP,
    BayesianMLPConfig,
    DropoutVGG,
    DropoutVGGConfig,
    NormalizedPolicy,
    PerceptionControlPolicy,
    PerceptionEnsemble,
    TrainingConfig,
    load_checkpoint,
    save_checkpoint,
    train_bayesian_policy,
)
from systems.perception.camera import CameraConfig
from systems.perception.novel_object import NovelObjectConfig
from systems.plants.cartpole import CartPoleParams
from systems.policy import SAMPLING_SCHEMES, PolicyConfig, uncertainty_columns
from systems.switch import UNCERTAINTY_NAMES, SwitchConfig

_LOG = logging.getLogger(__name__)


@dataclasses.dataclass
class VisionNetworkConfig:
    """The DropoutVGG of the vision learner (see ``systems.learning.DropoutVGGConfig``).

    Attributes:
        channels: Output channels of each VGG block (each block halves the image).
        convs_per_block: 3x3 convolutions per block.
        hidden: Width of the dense head layer.
        init_dropout_p: Initial drop probability of every concrete-dropout layer.
        input_dropout: Spatial dropout on the input frames too (``DropoutVGGConfig``).
        faithful_variance: The log-variance read through a stop-gradient
            (``DropoutVGGConfig.faithful_variance``).
    """

    channels: list[int] = dataclasses.field(
        default_factory=lambda: [16, 32, 32]
    )  # three blocks: 32x64 -> 4x8; small enough to train on 2 CPU cores in minutes
    convs_per_block: int = 1  # one conv per block keeps the trunk ~2 MMAC per frame stack
    hidden: int = 128  # the head MC samples are cheap at this width
    init_dropout_p: float = 0.1  # concrete dropout learns the rates from here
    input_dropout: bool = True  # Gal's layout (the end-to-end learner's measured figures,
    # taken with camera.frame_interval: 2; set it to reproduce them)
    faithful_variance: bool = False  # the paper's jointly trained split output layer


@dataclasses.dataclass
class VisionEvaluationConfig:
    """Checks specific to the vision learner.

    Attributes:
        learner_alone_trials: Seeded hanging starts for the learner alone, without objects.
        learner_alone_duration: Their length (s): swing-up plus holding.
        auroc_runs: Runs with an object (and their object-free twins) for the AUROC.
        uncertainty_window: Seconds after ``t'`` that count as "after the object appears".
        seed: Seed of these checks (disjoint from CEM's and the arms').
    """

    learner_alone_trials: int = 100  # the 100 seeded trials
    learner_alone_duration: float = 8.0  # as the state-based learner-alone check
    auroc_runs: int = 24  # x 200 ticks on each side: thousands of samples per AUROC
    uncertainty_window: float = 1.0  # the object stays; the first second is the hand-over's
    seed: int = 777


@dataclasses.dataclass
class DaggerConfig:
    """DAgger rounds after behaviour cloning (Ross, Gordon & Bagnell 2011).

    Each round the current learner drives alone from the task's hanging starts; the expert
    labels every state it visited (``DdpMpcController.label_states``: the same warm-started
    receding-horizon solves as in closed loop); the frames of those states are rendered and
    stacked as in the loop; the network is refit on all data so far, starting from the last
    round's weights and scaling. A cloned learner drifts into states the demonstrations never
    show; this shows it what the expert does there.

    Attributes:
        rounds: Rounds (0: behaviour cloning only).
        episodes: Learner episodes per round.
        duration: Their length (s).
        training: The refit of each round (from the previous weights, so few epochs).
        seed: Seed of the rounds' starts and masks (disjoint from the checks' and CEM's).
    """

    rounds: int = 1  # one round of 40 episodes: about 9 minutes with its selection on 2 cores
    episodes: int = 40  # x 400 ticks: 16k visited states per round
    duration: float = 8.0  # the learner-alone check's length: swing-up plus holding
    training: TrainingConfig = dataclasses.field(
        default_factory=lambda: TrainingConfig(
            batch_size=64,
            max_epochs=8,
            learning_rate=5e-4,
            patience=3,
            observation_normalization="global",
            snapshot_interval=2,
        )
    )  # fine-tuning: the weights start from the last round
    seed: int = 31337

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        if int(self.rounds) != self.rounds or self.rounds < 0:
            raise ValueError(f"DaggerConfig.rounds must be an integer >= 0, got {self.rounds}")
        if int(self.episodes) != self.episodes or self.episodes < 1:
            raise ValueError(f"DaggerConfig.episodes must be an integer >= 1, got {self.episodes}")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"DaggerConfig.duration must be finite and > 0, got {self.duration}")


@dataclasses.dataclass
class CheckpointSelectionConfig:
    """How a fit picks its weights among the epochs it went through.

    ``"validation_nll"`` keeps the epoch with the lowest held-out NLL. ``"closed_loop"``
    rolls every candidate out alone (no objects) from ``trials`` seeded hanging starts of
    its own and keeps the one that succeeds most often. Ties go to the lower NLL. The
    candidates are the fit's snapshots from ``first_epoch`` on (every
    ``TrainingConfig.snapshot_interval`` epochs), its best-NLL epoch and, for a DAgger refit,
    the network it started from. The held-out NLL of the vision network is a poor guide to
    whether it balances (measured: NLL 2.083 succeeded in 1 of 40 runs, 2.076 in 6 of 40).

    Attributes:
        method: ``"closed_loop"`` or ``"validation_nll"``.
        first_epoch: Earlier snapshots are not candidates (they are far from converged).
        trials: Learner-alone runs per candidate.
        duration: Their length (s).
        seed: Seed of their starts and masks (disjoint from the checks', DAgger's and CEM's).
    """

    method: str = "closed_loop"
    first_epoch: int = 6
    trials: int = 20  # x 400 ticks: about 25 s per candidate with 2 workers
    duration: float = 8.0  # the learner-alone check's length
    seed: int = 2718

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        if self.method not in ("closed_loop", "validation_nll"):
            raise ValueError(
                "CheckpointSelectionConfig.method must be 'closed_loop' or 'validation_nll', "
                f"got {self.method!r}"
            )
        for name in ("first_epoch", "trials"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ValueError(f"CheckpointSelectionConfig.{name} must be an integer >= 1")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError("CheckpointSelectionConfig.duration must be finite and > 0")


LEARNERS = ("perception", "end_to_end")
"""``CartPoleVisionConfig.learner`` values."""


@dataclasses.dataclass
class PerceptionLearnerConfig:
    """The default camera learner: ``PerceptionControlPolicy`` with perception DAgger.

    A ``DropoutVGG`` perception learns the state from the frame stack. Its targets are the
    simulator's states, ``[x, xdot, sin theta, cos theta, thetadot]``, fitted with the
    faithful heteroscedastic loss (below). A Bayesian MLP controller learns the expert's
    control from the state, fitted on the demonstrations. Then each of ``dagger_rounds``
    rounds does three things: the composed learner drives alone (``DaggerConfig.episodes`` runs of
    ``DaggerConfig.duration`` from ``DaggerConfig.seed``); the frames of the states it visited
    are rendered; the perception is refit on all frames so far.

    The refit needs no expert. Every rendered frame has its state, so the learner's own visits
    are labelled for free. Its perception errors are worst there: measured with a plain CNN,
    theta and thetadot errors on the learner's near-upright states were 7x and 10x those on
    the demonstrations. The same refit, done with scratch scripts, took a composed learner (a
    plain deterministic CNN fitted to the state by squared error, then the state-based
    policy) from 3/30 to 19/30 to 28/30 alone over two rounds, with the stack 0.08 s apart
    (``camera.frame_interval = 4``). With this config the product learner (5 members) went
    0.00, 0.00 and 0.88 on its three rounds' starts and 95/100 alone after the last refit
    (session 7; one perception, session 6: 0.00, 0.05, 0.60 and 97/100; 7/100 with a novel
    object in view either way).
    Cloning the expert's force straight from pixels (``"end_to_end"``, stack 0.04 s apart)
    reached 16/100 (session 4) and 40/100 (session 5).

    The perception is trained with the faithful heteroscedastic loss (Stirn et al. 2023:
    ``TrainingConfig.loss = "faithful"`` with ``DropoutVGGConfig.faithful_variance``): the
    mean gets a squared error's gradient and the variance is fitted on the same features
    through a stop-gradient. With the paper's joint loss the same ``DropoutVGG`` read thetadot
    on held-out demonstration frames with R^2 0.63 (0.66 with beta-NLL), with the faithful
    loss 0.84, a squared error alone 0.86: the variance's gradient reshaped the features and
    the rate was read worse (session 6, one-off probes, 6 epochs, interval 4). One-cycle
    beats cosine annealing on the near-upright rate (R^2 0.73 vs 0.50 with a squared error).

    Attributes:
        network: The perception's ``DropoutVGG`` (its output is the 5 state features).
        training: The perception's fit on the demonstration frames.
        controller_hidden_sizes: Hidden layers of the controller ``BayesianMLP``.
        controller_training: The controller's fit (demonstration states -> expert force).
        dagger_rounds: Perception refits on the learner's visits.
        dagger_training: Each refit (from the last weights and scaling, so few epochs).
        ensemble_size: Perceptions trained from different seeds on the same frames, and
            each refit in every round: with more than one the perception is a
            ``PerceptionEnsemble`` (a Monte-Carlo draw is a member and its dropout masks).
    """

    network: VisionNetworkConfig = dataclasses.field(
        default_factory=lambda: VisionNetworkConfig(
            convs_per_block=1, input_dropout=False, faithful_variance=True
        )
    )  # no dropout on the input frames (it hides their motion); with the joint loss (session
    # 5) two convs per block read thetadot no better than one (R^2 0.74 vs 0.75) at twice the
    # first block's cost
    training: TrainingConfig = dataclasses.field(
        default_factory=lambda: TrainingConfig(
            batch_size=64,
            max_epochs=6,
            learning_rate=3e-3,
            patience=6,
            observation_normalization="global",
            learning_rate_schedule="one_cycle",
            loss="faithful",
        )
    )  # 6 one-cycle epochs: about 2 minutes on 2 cores; validation NLL still falls at the end
    controller_hidden_sizes: list[int] = dataclasses.field(default_factory=lambda: [256, 256])
    controller_training: TrainingConfig = dataclasses.field(
        default_factory=lambda: TrainingConfig(
            batch_size=256,
            max_epochs=120,
            learning_rate=2e-3,
            patience=25,
            observation_normalization="per_feature",
        )
    )  # the state-based job's recipe, shorter: about 1 s per epoch
    dagger_rounds: int = 3
    dagger_training: TrainingConfig = dataclasses.field(
        default_factory=lambda: TrainingConfig(
            batch_size=64,
            max_epochs=3,
            learning_rate=1.5e-3,
            patience=3,
            observation_normalization="global",
            learning_rate_schedule="one_cycle",
            loss="faithful",
        )
    )  # the epochs, peak rate and schedule of the plain-CNN scratch refits (3/30 -> 28/30)
    ensemble_size: int = 5  # one perception's MC dropout variance barely saw the object
    # (before vs after t' AUROC 0.45); the disagreement of 4 / 5 members did (0.97 / 0.98;
    # full MC over members and masks 0.956 / 0.963 with the refits' drop rates, session 7)

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        if int(self.ensemble_size) != self.ensemble_size or self.ensemble_size < 1:
            raise ValueError(
                "PerceptionLearnerConfig.ensemble_size must be an integer >= 1, "
                f"got {self.ensemble_size}"
            )
        if int(self.dagger_rounds) != self.dagger_rounds or self.dagger_rounds < 0:
            raise ValueError(
                "PerceptionLearnerConfig.dagger_rounds must be an integer >= 0, "
                f"got {self.dagger_rounds}"
            )
        if not self.controller_hidden_sizes or min(self.controller_hidden_sizes) < 1:
            raise ValueError("PerceptionLearnerConfig.controller_hidden_sizes must be widths >= 1")


@dataclasses.dataclass
class CartPoleVisionConfig:
    """The whole vision reproduction. Defaults are the experiment's embedded config.

    Attributes:
        output_dir: Where everything is written.
        demonstrations: Expert DART demonstrations (states; rendered afterwards).
        heldout: Held-out demonstrations (another seed) for RMSE, coverage and the CEM start.
        camera: The camera and the frame stack.
        network: The DropoutVGG.
        training: Training hyper-parameters.
        training_subsample: Train on every n-th demonstration tick.
        learner: ``"perception"`` (default: ``PerceptionLearnerConfig``, a DropoutVGG
            perception of the state and a Bayesian MLP controller, perception DAgger) or
            ``"end_to_end"`` (the DropoutVGG clones the expert's force from the frames, then
            expert-relabelled DAgger rounds with closed-loop checkpoint selection).
        perception: The perception learner's settings.
        selection: How the end-to-end fit and each of its DAgger refits pick their weights.
        dagger: DAgger rounds: their rollouts serve both learners; ``rounds`` and
            ``training`` are the end-to-end learner's.
        training_seed: Seed of initialisation, split, shuffling and masks.
        policy: The learner system; ``sampling`` picks full MC or the fast head-only scheme,
            ``uncertainty_of`` the force's or the state estimate's variance (``"state"``
            needs ``learner = "perception"``).
        switch: Which of the policy's variances the threshold is compared with (the
            threshold and arming time are set per rollout).
        mpc: The expert.
        simulation: Integrator settings.
        plant: The cart-pole.
        novel_objects: Where the novel objects are drawn from.
        cem: Algorithm 2's settings (the disturbance window, T).
        evaluation: The arms (trials, grid, sweep) as in the fully observable job; the grid
            in the switching signal's unit.
        checks: Learner alone, AUROC.
        workers: Rollout and rendering processes (results do not depend on it).
        training_threads: Torch threads for training (a config value, not ``workers``:
            floating-point reductions depend on the thread count, results must not).
        reuse: Reuse the demonstrations and the trained network when their configs match.
    """

    output_dir: str = "results/cartpole_vision"
    demonstrations: DemonstrationConfig = dataclasses.field(
        default_factory=DemonstrationConfig
    )  # the state-based job's DART runs: 150 episodes, 60k frames
    heldout: DemonstrationConfig = dataclasses.field(
        default_factory=lambda: DemonstrationConfig(episodes=15, seed=1)
    )  # 6k held-out frames from another seed
    camera: CameraConfig = dataclasses.field(
        default_factory=lambda: CameraConfig(
            frames=4, frame_interval=4, pole_radius=0.08, height=0.1, fov_y_degrees=34.0
        )
    )  # 4 frames 0.08 s apart: the stack spans 0.24 s, so sub-pixel motion adds up (a plain
    # CNN read thetadot near upright with R^2 0.75 from it, 0.64 with 0.04 s spacing). Level
    # with the pivot, +-2.75 m of rail (the track's +-2.4 m and the cart) fill the 64 px, and
    # the pole is drawn 0.16 m thick (~2 px): held-out NLL 2.09 after 14 epochs against 2.15
    # with the default view and a 0.08 m pole
    network: VisionNetworkConfig = dataclasses.field(default_factory=VisionNetworkConfig)
    training: TrainingConfig = dataclasses.field(
        default_factory=lambda: TrainingConfig(
            batch_size=64,
            max_epochs=30,
            learning_rate=1e-3,
            patience=6,
            observation_normalization="global",
            snapshot_interval=2,
        )
    )  # CNN epochs are costly on CPU: small batches (more steps per second), early stopping;
    # images are normalised globally; snapshots every 2 epochs for the closed-loop selection
    training_subsample: int = 2  # ticks 0.02 s apart are near duplicates: half the cost
    learner: str = "perception"  # 95/100 alone; "end_to_end" reached 40/100 (interval 2)
    perception: PerceptionLearnerConfig = dataclasses.field(default_factory=PerceptionLearnerConfig)
    selection: CheckpointSelectionConfig = dataclasses.field(
        default_factory=CheckpointSelectionConfig
    )
    dagger: DaggerConfig = dataclasses.field(default_factory=DaggerConfig)
    training_seed: int = 0
    policy: PolicyConfig = dataclasses.field(
        default_factory=lambda: PolicyConfig(
            num_samples=32, sampling="head", uncertainty_of="state"
        )
    )  # the K = 32 with the fast scheme; full MC is measured beside it. The switch
    # reads the perception's uncertainty about the state: a novel object is a perception
    # failure, and the force's variance is dominated by the swing-up's (aleatoric) spread
    switch: SwitchConfig = dataclasses.field(
        default_factory=lambda: SwitchConfig(uncertainty="epistemic")
    )  # the state's epistemic variance: the object is novel input, not label noise (the
    # perception's aleatoric variance is largest in the swing-up, before any object)
    mpc: MpcConfig = dataclasses.field(default_factory=MpcConfig)
    simulation: SimulationConfig = dataclasses.field(default_factory=SimulationConfig)
    plant: CartPoleParams = dataclasses.field(default_factory=CartPoleParams)
    novel_objects: NovelObjectConfig = dataclasses.field(default_factory=NovelObjectConfig)
    cem: CemConfig = dataclasses.field(
        default_factory=lambda: CemConfig(
            disturbance_time_range=[0.5, 2.0], environments_per_episode=8
        )
    )  # the object may appear during the swing-up or once balancing. 8 shared environments
    # per threshold, not the state job's 4: with 4, CEM settled at 18.7, whose mean reward
    # over the 100 evaluation trials (189) was below expert-only's (200): the 4-environment
    # estimate of the reward was too noisy for the object's failure rate at that threshold
    evaluation: ThresholdEvaluationConfig = dataclasses.field(
        default_factory=lambda: ThresholdEvaluationConfig(grid=[0.03, 0.3, 3.0])
    )  # the state job's arms; its grid (0.3 / 3 / 30 N^2) moved to the decades of the
    # switching signal, the state's epistemic variance (held-out quantiles: mu0 0.16)
    checks: VisionEvaluationConfig = dataclasses.field(default_factory=VisionEvaluationConfig)
    workers: int = 2  # this machine's cores
    training_threads: int = 2  # this machine's cores
    reuse: bool = True


def vgg_config(
    config: CartPoleVisionConfig,
    output_dim: int = 1,
    network: VisionNetworkConfig | None = None,
    **regularizers: float,
) -> DropoutVGGConfig:
    """The ``DropoutVGGConfig`` of ``network`` (default ``config.network``; input shape from
    the camera)."""
    network = config.network if network is None else network
    return DropoutVGGConfig(
        input_shape=config.camera.observation_shape,
        output_dim=output_dim,
        channels=tuple(network.channels),
        convs_per_block=network.convs_per_block,
        hidden=network.hidden,
        init_dropout_p=network.init_dropout_p,
        input_dropout=network.input_dropout,
        faithful_variance=network.faithful_variance,
        **regularizers,
    )


def untrained_learner(config: CartPoleVisionConfig) -> torch.nn.Module:
    """A randomly initialised network of ``config``'s learner architecture (for timing: the
    cost of a decision does not depend on the weights)."""
    if config.learner == "end_to_end":
        return DropoutVGG(vgg_config(config)).eval()
    shape = config.camera.observation_shape
    features = 5  # state_to_observation: x, xdot, sin, cos, thetadot
    members = [
        NormalizedPolicy(
            DropoutVGG(vgg_config(config, output_dim=features, network=config.perception.network)),
            torch.zeros(shape),
            torch.ones(shape),
            torch.zeros(features),
            torch.ones(features),
        )
        for _ in range(int(config.perception.ensemble_size))
    ]
    perception = _as_perception(members)
    controller = NormalizedPolicy(
        BayesianMLP(
            config=BayesianMLPConfig(
                input_dim=features,
                output_dim=1,
                hidden_sizes=tuple(config.perception.controller_hidden_sizes),
            )
        ),
        torch.zeros(features),
        torch.ones(features),
        torch.zeros(1),
        torch.ones(1),
    )
    return PerceptionControlPolicy(perception, controller).eval()


def build_vision_rollout(checkpoint: str, config_yaml: str, sampling: str | None = None):
    """Worker-side factory: the hybrid loop with the camera observation (picklable args).

    ``sampling`` overrides ``policy.sampling`` (to run full MC beside the fast scheme).
    """
    from diagrams.tasks.cartpole_camera import CartPoleCameraObservation

    config = yaml_load_typed(schema=CartPoleVisionConfig, data=config_yaml)
    policy = config.policy
    if sampling is not None:
        policy = dataclasses.replace(policy, sampling=sampling)
    model, _ = load_checkpoint(checkpoint)
    observation = CartPoleCameraObservation(config.camera, config.plant, with_novel_object=True)
    return MakeHybridRollout(
        CartPoleTask(config.plant),
        model,
        policy,
        config.mpc,
        switch=config.switch,
        observation=observation,
        observation_shape=observation.observation_shape,
        simulation=config.simulation,
    )


# -- stages ---------------------------------------------------------------------------------


def image_observations(demonstrations, config: CartPoleVisionConfig, progress: bool):
    """Renders every demonstration state; returns ``(observations, frames_with_object)``.

    Raises RuntimeError if any frame's label image shows the novel object: the learner must
    never have seen it.
    """
    rendered = render_frames(
        demonstrations.states,
        config.camera,
        config.plant,
        check_labels=True,
        workers=config.workers,
        progress=progress,
    )
    camera = config.camera
    observations = stack_frames(
        rendered.frames, demonstrations.episodes, camera.frames, camera.frame_interval
    )
    with_object = int(np.count_nonzero(rendered.novel_object_pixels != 0))
    if with_object:
        raise RuntimeError(f"{with_object} demonstration frames show the novel object")
    return observations, with_object


def _training_stamp(config: CartPoleVisionConfig, demonstrations) -> str:
    """What the behaviour-cloning fit depends on (a checkpoint is reused only if it matches)."""
    stamp = yaml_dump_typed(config.network) + yaml_dump_typed(config.training)
    stamp += yaml_dump_typed(config.camera) + demonstrations.config_yaml
    stamp += f"seed: {config.training_seed}\nsubsample: {config.training_subsample}\n"
    stamp += f"training_threads: {config.training_threads}\n"
    stamp += yaml_dump_typed(config.selection)
    return stamp


def _learner_alone_success(
    config: CartPoleVisionConfig, model: torch.nn.Module, path: Path
) -> float:
    """Success rate of ``model`` driving alone on the selection's seeded starts (no objects).

    The model is written to ``path`` for the worker processes and removed afterwards.
    """
    selection = config.selection
    save_checkpoint(path, model, {})
    try:
        factory = functools.partial(build_vision_rollout, str(path), yaml_dump_typed(config))
        with RolloutPool(factory, config.workers) as pool:
            (result,), _ = evaluate_thresholds(
                pool,
                [math.inf],
                selection.trials,
                None,
                config.cem.disturbance_time_range,
                selection.duration,
                selection.seed,
            )
    finally:
        path.unlink(missing_ok=True)
    return result["success_rate"]


def select_weights(
    config: CartPoleVisionConfig,
    result,
    path: Path,
    first_epoch: int,
    starting_model: torch.nn.Module | None = None,
) -> tuple[torch.nn.Module, dict]:
    """Picks a fit's weights by ``config.selection`` (see ``CheckpointSelectionConfig``).

    Args:
        config: The experiment (its selection, workers, camera and expert).
        result: The fit's ``TrainingResult`` (with snapshots for the closed-loop method).
        path: The checkpoint being made; candidates are written beside it while evaluated.
        first_epoch: Snapshots before this epoch are not candidates.
        starting_model: For a refit, the network it started from (a candidate too, listed as
            epoch 0; it wins only if it succeeds strictly more often).

    Returns:
        ``(model, summary)``; the summary lists every candidate's epoch, validation NLL and
        learner-alone success rate, and the chosen epoch.
    """
    selection = config.selection
    selection.validate()
    if selection.method == "validation_nll":
        return result.model, {"method": selection.method, "chosen_epoch": result.best_epoch}
    history = result.history.val_nll
    candidates = [(result.best_epoch, result.model, float(result.val_nll))]
    candidates += [
        (epoch, result.policy_at(epoch), float(history[epoch - 1]))
        for epoch in sorted(result.snapshots)
        if epoch >= first_epoch and epoch != result.best_epoch
    ]
    if len(candidates) == 1 and starting_model is None:
        _LOG.warning(
            "closed-loop selection has one candidate: no snapshots from epoch %d on", first_epoch
        )
    if starting_model is not None:
        candidates.append((0, starting_model, math.inf))
    rows = []
    for epoch, model, nll in candidates:
        success = _learner_alone_success(
            config, model, path.with_name(f"{path.stem}.candidate_{epoch}.pt")
        )
        _LOG.info("selection: epoch %d, NLL %.4f, learner alone %.2f", epoch, nll, success)
        rows.append({"epoch": epoch, "validation_nll": nll, "learner_success_rate": success})
    # Most successes first, then the lower NLL (the starting network's is inf: it loses ties).
    best = min(
        range(len(rows)),
        key=lambda i: (-rows[i]["learner_success_rate"], rows[i]["validation_nll"]),
    )
    summary = {
        "method": selection.method,
        "trials": selection.trials,
        "candidates": rows,
        "chosen_epoch": rows[best]["epoch"],
    }
    return candidates[best][1], summary


def _fit_or_reuse(
    path: Path, stamp: str, reuse: bool, fit, select=None
) -> tuple[torch.nn.Module, dict]:
    """Loads ``path`` if its stamp matches (and ``reuse``), else runs ``fit()`` and saves it.

    ``select(result) -> (model, selection summary)`` picks the weights to keep (default: the
    fit's best validation NLL).
    """
    if reuse and path.exists():
        model, extra = load_checkpoint(path)
        if extra.get("stamp") == stamp:
            return model, extra["summary"]
    start = time.perf_counter()
    result = fit()
    model, selection = (result.model, None) if select is None else select(result)
    summary = training_summary(result, time.perf_counter() - start) | {
        "val_nll_history": [float(v) for v in result.history.val_nll],
    }
    if selection is not None:
        summary["selection"] = selection
    save_checkpoint(path, model, {"stamp": stamp, "summary": summary})
    return model, summary


def train_vision_policy(
    config: CartPoleVisionConfig, observations: np.ndarray, demonstrations, path: Path, progress
):
    """Trains (or reuses) the DropoutVGG on every ``training_subsample``-th demonstration tick.

    Returns ``(model, training summary)``.
    """

    def factory(weight_regularizer: float, dropout_regularizer: float) -> DropoutVGG:
        return DropoutVGG(
            vgg_config(
                config,
                weight_regularizer=weight_regularizer,
                dropout_regularizer=dropout_regularizer,
            )
        )

    keep = slice(None, None, config.training_subsample)
    return _fit_or_reuse(
        path,
        _training_stamp(config, demonstrations),
        config.reuse,
        lambda: train_bayesian_policy(
            factory,
            observations[keep],
            demonstrations.controls[keep],
            config.training,
            seed=config.training_seed,
            progress=progress,
        ),
        lambda result: select_weights(config, result, path, config.selection.first_epoch),
    )


def _learner_visits(
    config: CartPoleVisionConfig, checkpoint: Path, round_index: int, path: Path, stamp: str
) -> dict[str, np.ndarray]:
    """One DAgger round's data: the learner drives alone, the expert labels what it visited.

    Saved to ``path`` (``states``, ``labels``, ``episodes``, ``success``) and reused when its
    stamp matches.
    """
    if config.reuse and path.exists():
        with np.load(path, allow_pickle=False) as data:
            if str(data["stamp"]) == stamp:
                return {key: data[key] for key in ("states", "labels", "episodes", "success")}
    dagger = config.dagger
    specs = [
        RolloutSpec(
            threshold=math.inf,
            seed_words=(dagger.seed, round_index, episode),
            disturbance=None,
            disturbance_time_range=tuple(config.cem.disturbance_time_range),
            duration=dagger.duration,
            probes=("relabel",),
        )
        for episode in range(dagger.episodes)
    ]
    factory = functools.partial(build_vision_rollout, str(checkpoint), yaml_dump_typed(config))
    with RolloutPool(factory, config.workers) as pool:
        outcomes = pool.map(specs)
    visits = [o.probes["relabel"] for o in outcomes]
    data = {
        "states": np.concatenate([v["states"] for v in visits]),
        "labels": np.concatenate([v["labels"] for v in visits]),
        "episodes": np.concatenate(
            [np.full(len(v["states"]), index) for index, v in enumerate(visits)]
        ),
        "success": np.array([o.success for o in outcomes]),
    }
    buffer = io.BytesIO()
    np.savez_compressed(buffer, stamp=np.array(stamp), **data)
    with atomic_path(path) as temporary:
        temporary.write_bytes(buffer.getvalue())
    return data


def dagger_stage(
    config: CartPoleVisionConfig,
    model: torch.nn.Module,
    checkpoint: Path,
    observations: np.ndarray,
    demonstrations,
    progress: bool,
) -> tuple[torch.nn.Module, Path, list[dict]]:
    """``config.dagger.rounds`` DAgger rounds after the behaviour-cloning fit ``checkpoint``.

    Returns the final model, its checkpoint and one summary per round (the learner's success
    on that round's starts before the refit, the states it added, the refit's summary).
    """
    dagger = config.dagger
    dagger.validate()
    keep = slice(None, None, config.training_subsample)
    observation_parts = [observations[keep]]
    label_parts = [np.asarray(demonstrations.controls[keep], dtype=float)]
    stamp = _training_stamp(config, demonstrations) + yaml_dump_typed(dagger)
    output = Path(config.output_dir)
    rounds = []
    for round_index in range(dagger.rounds):
        stamp += f"round: {round_index}\n"
        visits = _learner_visits(
            config, checkpoint, round_index, output / f"dagger_round_{round_index}.npz", stamp
        )
        observation_parts.append(_render_visits(config, visits, progress))
        label_parts.append(visits["labels"][:, None])
        success = float(np.mean(visits["success"]))
        _LOG.info(
            "DAgger round %d: learner alone %.2f on its starts, %d states added",
            round_index,
            success,
            len(visits["states"]),
        )
        network = model  # fine-tuned in place, with its observation and force scaling
        starting_network = copy.deepcopy(model)  # a selection candidate, untouched by the refit
        checkpoint = output / f"policy_dagger_{round_index}.pt"
        model, summary = _fit_or_reuse(
            checkpoint,
            stamp,
            config.reuse,
            # Called only when no matching checkpoint exists: the 2 GB concatenation with it.
            lambda network=network, seed=config.training_seed + 1 + round_index: (
                train_bayesian_policy(
                    network,
                    np.concatenate(observation_parts),
                    np.concatenate(label_parts),
                    dagger.training,
                    seed=seed,
                    progress=progress,
                )
            ),
            # The refit may be worse than the network it started from: that one competes too.
            lambda result, start=starting_network, path=checkpoint: select_weights(
                config, result, path, 1, starting_model=start
            ),
        )
        rounds.append(
            {
                "round": round_index,
                "learner_success_rate_before_refit": success,
                "states_added": int(len(visits["states"])),
                "training_samples": int(sum(len(part) for part in label_parts)),
                "training": summary,
            }
        )
    return model, checkpoint, rounds


def _render_visits(config: CartPoleVisionConfig, visits: dict, progress: bool) -> np.ndarray:
    """The stacked observations of a round's visited states (no frame may show the object)."""
    camera = config.camera
    rendered = render_frames(
        visits["states"],
        camera,
        config.plant,
        check_labels=True,
        workers=config.workers,
        progress=progress,
    )
    if np.count_nonzero(rendered.novel_object_pixels != 0):
        raise RuntimeError("a DAgger frame shows the novel object")
    return stack_frames(rendered.frames, visits["episodes"], camera.frames, camera.frame_interval)


def _member_path(output: Path, stem: str, member: int) -> Path:
    """``stem.pt`` for member 0 (a single perception's file), ``stem_member_M.pt`` after."""
    return output / (f"{stem}.pt" if member == 0 else f"{stem}_member_{member}.pt")


def _as_perception(members: list[torch.nn.Module]) -> torch.nn.Module:
    return members[0] if len(members) == 1 else PerceptionEnsemble(members)


def _ensemble_summary(summaries: list[dict]) -> dict:
    """Member 0's fit summary, with every member's beside it and their summed seconds."""
    if len(summaries) == 1:
        return summaries[0]
    return summaries[0] | {
        "train_seconds": float(sum(summary["train_seconds"] for summary in summaries)),
        "members": summaries,
    }


def perception_stage(
    config: CartPoleVisionConfig,
    observations: np.ndarray,
    demonstrations,
    progress: bool,
) -> tuple[torch.nn.Module, Path, dict, list[dict]]:
    """Trains (or reuses) the perception learner (``PerceptionLearnerConfig``).

    With ``ensemble_size`` M > 1, M perceptions are fitted from seeds ``training_seed +
    100 m`` and each is refit in every round; the learner that drives the rounds uses the
    ``PerceptionEnsemble``. Member 0 and the controller keep the single perception's stamps
    and files, so growing an ensemble reuses them; the rounds' stamps include M.

    Returns the composed policy, its checkpoint (``policy.pt``), the summaries of the
    perception's and the controller's fits, and one summary per perception DAgger round (the
    learner's success on that round's starts before the refit, the states it added, the refit).
    """
    settings = config.perception
    settings.validate()
    config.dagger.validate()
    output = Path(config.output_dir)
    keep = slice(None, None, config.training_subsample)
    frames = [observations[keep]]
    states = [state_to_observation(demonstrations.states[keep])]
    size = int(settings.ensemble_size)
    settings_text = yaml_dump_typed(dataclasses.replace(settings, ensemble_size=1))
    settings_text = settings_text.replace("ensemble_size: 1\n", "")
    stamp = _training_stamp(config, demonstrations) + settings_text

    def perception_factory(weight_regularizer: float, dropout_regularizer: float) -> DropoutVGG:
        return DropoutVGG(
            vgg_config(
                config,
                output_dim=states[0].shape[1],
                network=settings.network,
                weight_regularizer=weight_regularizer,
                dropout_regularizer=dropout_regularizer,
            )
        )

    members, summaries = [], []
    for member in range(size):
        network, summary = _fit_or_reuse(
            _member_path(output, "perception", member),
            stamp + (f"ensemble member: {member}\n" if member else ""),
            config.reuse,
            lambda seed=config.training_seed + 100 * member: train_bayesian_policy(
                perception_factory,
                frames[0],
                states[0],
                settings.training,
                seed=seed,
                progress=progress,
            ),
        )
        members.append(network)
        summaries.append(summary)
    perception_summary = _ensemble_summary(summaries)
    controller_inputs = state_to_observation(demonstrations.states)
    controller, controller_summary = _fit_or_reuse(
        output / "controller.pt",
        stamp,
        config.reuse,
        lambda: train_bayesian_policy(
            BayesianMLPConfig(
                input_dim=controller_inputs.shape[1],
                output_dim=1,
                hidden_sizes=tuple(settings.controller_hidden_sizes),
                init_dropout_p=config.network.init_dropout_p,
            ),
            controller_inputs,
            demonstrations.controls,
            settings.controller_training,
            seed=config.training_seed,
            progress=progress,
        ),
    )
    checkpoint = output / "policy.pt"
    if size > 1:
        stamp += f"ensemble size: {size}\n"
    model = PerceptionControlPolicy(_as_perception(members), controller)
    save_checkpoint(checkpoint, model, {"stamp": stamp})
    rounds = []
    for round_index in range(settings.dagger_rounds):
        stamp += f"perception round: {round_index}\n"
        visits = _learner_visits(
            config,
            checkpoint,
            round_index,
            output / f"perception_round_{round_index}.npz",
            stamp,
        )
        frames.append(_render_visits(config, visits, progress))
        states.append(state_to_observation(visits["states"]))
        success = float(np.mean(visits["success"]))
        _LOG.info(
            "perception round %d: learner alone %.2f on its starts, %d states added",
            round_index,
            success,
            len(visits["states"]),
        )
        summaries = []
        refit_seed = config.training_seed + 1 + round_index
        round_frames, round_states = np.concatenate(frames), np.concatenate(states)
        for member in range(size):
            # Fine-tunes the member in place (its image and state scaling are kept).
            refit = functools.partial(
                train_bayesian_policy,
                members[member],
                round_frames,
                round_states,
                settings.dagger_training,
                seed=refit_seed + 100 * member,
                progress=progress,
            )
            members[member], summary = _fit_or_reuse(
                _member_path(output, f"perception_round_{round_index}", member),
                stamp + (f"ensemble member: {member}\n" if member else ""),
                config.reuse,
                refit,
            )
            summaries.append(summary)
        del round_frames, round_states
        model = PerceptionControlPolicy(_as_perception(members), controller)
        save_checkpoint(checkpoint, model, {"stamp": stamp})
        rounds.append(
            {
                "round": round_index,
                "learner_success_rate_before_refit": success,
                "states_added": int(len(visits["states"])),
                "training_samples": int(sum(len(part) for part in states)),
                "training": _ensemble_summary(summaries),
            }
        )
    training = {
        "learner": "perception",
        "ensemble_size": size,
        "perception": perception_summary,
        "controller": controller_summary,
        "train_seconds": perception_summary["train_seconds"] + controller_summary["train_seconds"],
    }
    return model, checkpoint, training, rounds


def _traces_specs(config: CartPoleVisionConfig, with_objects: bool) -> list[RolloutSpec]:
    checks = config.checks
    return [
        RolloutSpec(
            threshold=math.inf,
            seed_words=(checks.seed, 31, run),  # object and twin share start, t' and masks
            disturbance=NovelObjectFamily(config.novel_objects) if with_objects else None,
            disturbance_time_range=tuple(config.cem.disturbance_time_range),
            duration=config.cem.duration,
            uncertainty_window=checks.uncertainty_window,
            probes=("uncertainty_trace",),
        )
        for run in range(checks.auroc_runs)
    ]


def uncertainty_separation(
    pool: RolloutPool, config: CartPoleVisionConfig, label: str
) -> tuple[dict, list[RolloutOutcome], list[RolloutOutcome]]:
    """AUROC of the switching uncertainty: object-free twins (negatives) vs after ``t'``.

    Each run with an object has an object-free twin (same start, ``t'``, masks). Negatives
    are every tick of the twins; positives the ticks in ``[t', t' + window)`` of the object
    runs. ``before_vs_after`` uses the object runs' own ticks before ``t'`` as negatives.
    The learner drives throughout (no hand-over).
    """
    window = config.checks.uncertainty_window
    objects = pool.map(_traces_specs(config, True))
    twins = pool.map(_traces_specs(config, False))
    negatives, positives, before = [], [], []
    for run, twin in zip(objects, twins, strict=True):
        times, total = np.asarray(run.uncertainty_trace).T
        positives.append(
            total[(times >= run.disturbance_time) & (times < run.disturbance_time + window)]
        )
        before.append(total[times < run.disturbance_time])
        negatives.append(np.asarray(twin.uncertainty_trace)[:, 1])
    negatives, positives, before = (
        np.nan_to_num(np.concatenate(v), posinf=1e12) for v in (negatives, positives, before)
    )
    return (
        {
            "scheme": label,
            "runs": len(objects),
            "auroc": auroc(negatives, positives),
            "auroc_before_vs_after": auroc(before, positives),
            "median_without_object": float(np.median(negatives)),
            "median_after_object": float(np.median(positives)),
        },
        objects,
        twins,
    )


def size_relation(outcomes: list[RolloutOutcome]) -> dict:
    """Mean uncertainty after ``t'`` against object size (learner-only rollouts)."""
    sizes = np.array([o.object_size for o in outcomes])
    means = np.array([o.mean_uncertainty_after for o in outcomes])
    keep = np.isfinite(sizes) & np.isfinite(means)
    sizes, means = sizes[keep], means[keep]
    ranks = np.argsort(np.argsort(sizes)), np.argsort(np.argsort(means))
    spearman = float(np.corrcoef(*ranks)[0, 1]) if len(sizes) > 2 else math.nan
    edges = np.quantile(sizes, [0.0, 1 / 3, 2 / 3, 1.0]) if len(sizes) else np.zeros(4)
    bins = []
    for low, high in zip(edges[:-1], edges[1:], strict=True):
        inside = (sizes >= low) & (sizes <= high)
        bins.append(
            {
                "size_range_m": [float(low), float(high)],
                "median_uncertainty": float(np.median(means[inside])) if inside.any() else None,
            }
        )
    return {
        "spearman_size_vs_uncertainty": spearman,
        "by_size_tercile": bins,
        "sizes_m": sizes.tolist(),
        "mean_uncertainty_after": means.tolist(),
    }


# -- figures and report ---------------------------------------------------------------------


def threshold_unit(config: CartPoleVisionConfig) -> str:
    """The unit of the compared uncertainty (and so of the thresholds)."""
    return "label std^2" if config.policy.uncertainty_of == "state" else "N^2"


def uncertainty_label(config: CartPoleVisionConfig) -> str:
    """What the switch compares, with its unit (for figures and the report)."""
    quantity = "state" if config.policy.uncertainty_of == "state" else "force"
    return f"{quantity} {config.switch.uncertainty} variance [{threshold_unit(config)}]"


def _plot_size(relation: dict, path: Path, label: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 4))
    axis.scatter(relation["sizes_m"], relation["mean_uncertainty_after"], s=12)
    axis.set_yscale("log")
    axis.set_xlabel("novel object size [m]")
    axis.set_ylabel(f"mean {label}, 1 s after t'", fontsize=8)
    axis.set_title(f"Spearman rho = {relation['spearman_size_vs_uncertainty']:.2f}")
    figure.tight_layout()
    save_figure(figure, path)


def _plot_auroc(object_runs: list[RolloutOutcome], path: Path, scheme: str, label: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(7, 4))
    for run in object_runs[:6]:
        times, total = np.asarray(run.uncertainty_trace).T
        line = axis.semilogy(times - run.disturbance_time, total, lw=1)[0]
        line.set_label(f"object {run.object_size:.2f} m")
    axis.axvline(0.0, color="k", ls=":")
    axis.set_xlabel("time since the object appeared [s]")
    axis.set_ylabel(label, fontsize=8)
    axis.set_title(f"Learner-only runs ({scheme} sampling)")
    axis.legend(fontsize=7)
    figure.tight_layout()
    save_figure(figure, path)


def _plot_frames(config: CartPoleVisionConfig, states: np.ndarray, path: Path) -> None:
    """What the network sees: one frame stack without and with a drawn novel object."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    _, appears, _ = rollout_draws(CartPoleTask(config.plant), _traces_specs(config, True)[0])
    novel_object = appears.spec
    frames = config.camera.frames
    stacks = [
        render_frames(states, config.camera, config.plant, False, progress=False, **extra).frames
        for extra in ({}, {"novel_object": novel_object})
    ]
    figure, axes = plt.subplots(2, frames, figsize=(3 * frames, 3.2), squeeze=False)
    for row, (stack, name) in enumerate(zip(stacks, ("no object", "novel object"), strict=True)):
        for column in range(frames):
            axes[row, column].imshow(stack[column], cmap="gray", vmin=0, vmax=1)
            ticks = (column - frames + 1) * config.camera.frame_interval
            axes[row, column].set_title(f"{name}, tick {ticks:+d}", fontsize=8)
            axes[row, column].axis("off")
    figure.tight_layout()
    save_figure(figure, path)


def _chosen_row(selection: dict) -> dict | None:
    """The selection table's row of the chosen epoch (None for the NLL-only method)."""
    for row in selection.get("candidates", []):
        if row["epoch"] == selection["chosen_epoch"]:
            return row
    return None


def _report(metrics: dict, timings: dict) -> str:
    arms = metrics["scenario"]["arms"]
    rows = [
        ("learned", arms["learned"]),
        ("learner only", arms["learner_only"]),
        ("expert only", arms["expert_only"]),
        ("sweep best", arms["sweep_best"]),
    ] + [(f"grid {g['threshold']:g}", g) for g in arms["grid"]["per_threshold"]]
    separation = metrics["uncertainty_separation"]
    fits = [("behaviour cloning", metrics["training"])] + [
        (f"DAgger round {r['round']}", r["training"]) for r in metrics["dagger"]
    ]
    kept = []
    for name, fit in fits:
        selection = fit.get("selection")
        if selection is None:
            continue
        text = f"{name}: epoch {selection['chosen_epoch']} ({selection['method']}"
        row = _chosen_row(selection)
        if row is not None:
            text += f", alone {row['learner_success_rate']:.2f} on {selection['trials']} starts"
        kept.append(text + ")")
    lines = [
        "# Partially observable cart-pole (camera images): learned switching threshold",
        "",
        f"Learner alone without objects: {metrics['learner_alone']}. Held-out force RMSE"
        f" {metrics['heldout']['rmse']:.2f} N, 95% coverage"
        f" {metrics['heldout']['coverage_95']:.3f}."
        f" Training frames with novel-object pixels: {metrics['training_frames_with_object']}."
        f" Wall time {timings['wall_seconds']:.0f} s with {timings['workers']} workers.",
        "",
        *([f"Weights kept: {'; '.join(kept)}.", ""] if kept else []),
        *(
            [f"The switch compares the {metrics['switching_uncertainty']}.", ""]
            if "switching_uncertainty" in metrics
            else []
        ),
        "| sampling | AUROC (object-free twins vs after t') | AUROC (before vs after t') |"
        " decision ms (median) |",
        "|---|---|---|---|",
    ]
    for scheme, values in separation.items():
        lines.append(
            f"| {scheme} | {values['auroc']:.3f} | {values['auroc_before_vs_after']:.3f} |"
            f" {timings['decision_ms'].get(scheme, math.nan):.2f} |"
        )
    lines += [
        "",
        "| arm | threshold | success | learner share | mean reward | hand-over delay (s) |",
        "|---|---|---|---|---|---|",
    ]
    for name, arm in rows:
        delay = arm["median_handover_delay_s"]
        lines.append(
            f"| {name} | {arm['threshold']:.4g} | {arm['success_rate']:.2f} |"
            f" {arm['learner_share']:.3f} | {arm['mean_reward']:.1f} |"
            f" {'-' if delay is None else f'{delay:.2f}'} |"
        )
    cem = metrics["scenario"]["cem"]
    size = metrics["uncertainty_vs_object_size"]
    lines += [
        "",
        f"CEM: mu0 {cem['mu0']:.3g} -> learned {metrics['scenario']['learned_threshold']:.3g};"
        f" sigma shrink {cem['sigma_shrink']:.1f}x; converged at episode"
        f" {cem['converged_episode']}.",
        f"Object size vs mean uncertainty after t' (learner only): Spearman"
        f" {size['spearman_size_vs_uncertainty']:.2f}; terciles "
        + ", ".join(
            f"{b['size_range_m'][0]:.2f}-{b['size_range_m'][1]:.2f} m: "
            f"{b['median_uncertainty']:.3g}"
            for b in size["by_size_tercile"]
            if b["median_uncertainty"] is not None
        ),
        "",
        "Figures: `cem_vision.png` (panels a-d as in the paper), `uncertainty_vs_size.png`,"
        " `uncertainty_auroc.png`, `frames.png`.",
    ]
    return "\n".join(lines) + "\n"


# -- the job --------------------------------------------------------------------------------


def run_cartpole_vision(config: CartPoleVisionConfig, progress: bool = True) -> dict:
    """The whole vision reproduction; writes the outputs and returns the metrics."""
    if int(config.training_subsample) != config.training_subsample or config.training_subsample < 1:
        raise ValueError(
            "CartPoleVisionConfig.training_subsample must be an integer >= 1, "
            f"got {config.training_subsample}"
        )
    if config.learner not in LEARNERS:
        raise ValueError(
            f"CartPoleVisionConfig.learner must be one of {LEARNERS}, got {config.learner!r}"
        )
    config.policy.validate()
    config.switch.validate()
    if config.policy.uncertainty_of == "state" and config.learner != "perception":
        raise ValueError(
            "CartPoleVisionConfig.policy.uncertainty_of 'state' needs learner 'perception' "
            f"(the {config.learner!r} learner has no state estimate): use 'control'"
        )
    config.camera.validate()
    config.selection.validate()
    started = time.perf_counter()
    output = Path(config.output_dir)
    output.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, config.training_threads))
    timings: dict = {"workers": config.workers}
    demonstrations = demonstrations_stage(
        config.demonstrations, output / "demonstrations.npz", config.reuse, progress, config.workers
    )
    heldout = demonstrations_stage(
        config.heldout,
        output / "heldout_demonstrations.npz",
        config.reuse,
        progress,
        config.workers,
    )
    stage = time.perf_counter()
    observations, frames_with_object = image_observations(demonstrations, config, progress)
    heldout_observations, heldout_with_object = image_observations(heldout, config, progress)
    timings["render_seconds"] = time.perf_counter() - stage
    if config.learner == "perception":
        stage = time.perf_counter()
        model, checkpoint, training, dagger_rounds = perception_stage(
            config, observations, demonstrations, progress
        )
        timings["training_seconds"] = training["train_seconds"]
        timings["dagger_seconds"] = sum(r["training"]["train_seconds"] for r in dagger_rounds)
        timings["perception_stage_seconds"] = time.perf_counter() - stage
    else:
        checkpoint = output / "policy.pt"
        model, training = train_vision_policy(
            config, observations, demonstrations, checkpoint, progress
        )
        timings["training_seconds"] = training["train_seconds"]
        stage = time.perf_counter()
        model, checkpoint, dagger_rounds = dagger_stage(
            config, model, checkpoint, observations, demonstrations, progress
        )
        timings["dagger_seconds"] = time.perf_counter() - stage
    del observations
    # One MC pass over the held-out frames gives both the calibration and the CEM start.
    prediction = predict_in_chunks(
        model,
        heldout_observations,
        config.policy.num_samples,
        config.training_seed,
        predict=SAMPLING_SCHEMES[config.policy.sampling],
    )
    held = prediction_metrics(prediction, heldout.controls)
    _LOG.info("held-out RMSE %.2f N, coverage %.3f", held["rmse"], held["coverage_95"])
    switch_index = UNCERTAINTY_NAMES.index(config.switch.uncertainty)
    uncertainty = uncertainty_columns(prediction, config.policy.uncertainty_of)[:, switch_index]
    del heldout_observations
    mu0, sigma0, sweep = start_and_sweep(uncertainty, config.cem, config.evaluation)
    torch.set_num_threads(1)
    config_yaml = yaml_dump_typed(config)
    metrics: dict = {
        "training_frames_with_object": frames_with_object + heldout_with_object,
        "training_frames": int(len(demonstrations) + len(heldout)),
        "heldout": held,
        # Wall-clock fit times go to timings.json only, at every depth (ensemble members too).
        "training": without_keys(training, ("train_seconds",)),
        "dagger": without_keys(dagger_rounds, ("train_seconds",)),
        "initial_distribution": {"mu0": mu0, "sigma0": sigma0},
        "episode_duration_s": config.cem.duration,
        "disturbance_time_range_s": list(config.cem.disturbance_time_range),
        "uncertainty_separation": {},
        "switching_uncertainty": uncertainty_label(config),
    }
    timings["decision_ms"] = {}
    schemes = [config.policy.sampling] + [
        s for s in SAMPLING_SCHEMES if s != config.policy.sampling
    ]
    object_runs = None
    for scheme in schemes:
        factory = functools.partial(build_vision_rollout, str(checkpoint), config_yaml, scheme)
        with RolloutPool(factory, config.workers) as pool:
            stage = time.perf_counter()
            separation, runs, twins = uncertainty_separation(pool, config, scheme)
            metrics["uncertainty_separation"][scheme] = separation
            _LOG.info("%s sampling: AUROC %.3f", scheme, separation["auroc"])
            timings["decision_ms"][scheme] = float(
                np.median([r.median_decision_ms for r in runs + twins])
            )
            timings[f"auroc_seconds_{scheme}"] = time.perf_counter() - stage
            if scheme != config.policy.sampling:
                continue
            object_runs = runs
            checks = config.checks
            (nominal,), _ = evaluate_thresholds(
                pool,
                [math.inf],
                checks.learner_alone_trials,
                None,
                config.cem.disturbance_time_range,
                checks.learner_alone_duration,
                checks.seed,
            )
            metrics["learner_alone"] = success_count(nominal)
            metrics["learner_alone_success_rate"] = nominal["success_rate"]
            _LOG.info("learner alone without objects: %s", metrics["learner_alone"])
            scenario = Scenario(
                label="vision",
                disturbance=NovelObjectFamily(config.novel_objects),
                stream=0,
                checkpoint=output / "cem_vision.json",
                description={"cart_mass": None},
            )
            timings["scenario"], scenario, outcomes = study_scenario(
                pool, config.cem, config.evaluation, (mu0, sigma0), sweep, scenario, progress
            )
            metrics["scenario"] = scenario | {
                "novel_objects": dataclasses.asdict(config.novel_objects)
            }
            metrics["uncertainty_vs_object_size"] = size_relation(outcomes["learner_only"])
            write_json(output / "metrics.json", metrics)  # partial results survive a crash
    separation = metrics["uncertainty_separation"]
    metrics["fast_scheme_auroc_gap"] = abs(
        separation["full"]["auroc"] - separation["head"]["auroc"]
    )
    plot_scenario(
        metrics["scenario"],
        output / "cem_vision.png",
        "Partially observable cart-pole (images), novel object at t'",
        unit=threshold_unit(config),
    )
    label = uncertainty_label(config)
    _plot_size(metrics["uncertainty_vs_object_size"], output / "uncertainty_vs_size.png", label)
    _plot_auroc(object_runs, output / "uncertainty_auroc.png", config.policy.sampling, label)
    interval = config.camera.frame_interval
    stack_states = heldout.states[50 : 51 + (config.camera.frames - 1) * interval : interval]
    _plot_frames(config, stack_states, output / "frames.png")
    timings["wall_seconds"] = time.perf_counter() - started
    write_json(output / "metrics.json", metrics)
    write_json(output / "timings.json", timings)
    write_text(output / "config.yaml", config_yaml)
    write_text(output / "report.md", _report(metrics, timings))
    return metrics | {"timings": timings}


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    config, progress = experiment_cli(argv, __doc__.splitlines()[0], CartPoleVisionConfig)
    metrics = run_cartpole_vision(config, progress=progress)
    arms = metrics["scenario"]["arms"]
    separation = metrics["uncertainty_separation"]
    print(f"learner alone (no objects): {metrics['learner_alone']}")
    print(
        "AUROC full MC {:.3f}, head-only {:.3f}".format(
            separation["full"]["auroc"], separation["head"]["auroc"]
        )
    )
    print(
        f"learned threshold {metrics['scenario']['learned_threshold']:.4g}:"
        f" success {arms['learned']['success_rate']:.2f},"
        f" learner share {arms['learned']['learner_share']:.3f}"
        f" (learner only {arms['learner_only']['success_rate']:.2f},"
        f" expert only {arms['expert_only']['success_rate']:.2f})"
    )
    print(f"wall time {metrics['timings']['wall_seconds']:.0f} s")
    print(f"outputs written to {Path(config.output_dir).resolve()}")


if __name__ == "__main__":
    main()
