"""The camera job's settings: the learner variants, DAgger, checkpoint selection, the checks,
and the whole job's typed config (``CartPoleVisionConfig``)."""

import dataclasses
import logging
import math

from pydrake.systems.analysis import SimulatorConfig

from diagrams.algorithms.cem import CemConfig
from diagrams.algorithms.certification import CertificationConfig
from diagrams.algorithms.deployable_config import (
    DeployableConfig,
    FamilyConfig,
    SwitchingRulesConfig,
)
from diagrams.algorithms.objectives import ObjectiveConfig
from diagrams.algorithms.threshold import (
    ThresholdEvaluationConfig,
)
from diagrams.imitation.demonstrations import DemonstrationConfig
from diagrams.loop_settings import share_loop_settings
from diagrams.tasks.cartpole import CartPoleTask, gym_simulator_config
from systems.control.mpc import MpcConfig
from systems.learning import (
    TrainingConfig,
    resolve_device,
)
from systems.perception.camera import CameraObservationConfig
from systems.perception.novel_object import NovelObjectConfig
from systems.plants.cartpole import CartPoleParams
from systems.policy import PolicyConfig
from systems.switch import SwitchConfig
from systems.validation import check_config_tree, check_count, check_positive, check_probability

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

    def validate(self, owner: str = "VisionNetworkConfig") -> None:
        """Raises ValueError naming the bad field (``owner`` is the path it sits at)."""
        if not self.channels:
            raise ValueError(f"{owner}.channels must name at least one block, got []")
        for index, width in enumerate(self.channels):
            check_count(owner, **{f"channels[{index}]": width})
        check_count(owner, convs_per_block=self.convs_per_block, hidden=self.hidden)
        check_probability(owner, init_dropout_p=self.init_dropout_p)


@dataclasses.dataclass
class VisionEvaluationConfig:
    """Checks specific to the vision learner.

    Attributes:
        learner_alone_trials: Seeded hanging starts for the learner alone, without objects.
        learner_alone_duration: Their length (s): swing-up plus holding.
        auroc_runs: Runs with an object (and their object-free twins) for the AUROC.
        uncertainty_window: Seconds after ``t'`` that count as "after the object appears".
        seed: Seed of these checks (disjoint from CEM's and the arms').
        compare_sampling: Measure the AUROC under the other sampling schemes too (full MC
            beside the fast head-only scheme: ``fast_scheme_auroc_gap``; the deterministic
            pass where the signal is the novelty); a full-MC decision costs about four
            head-only ones, so only the named config ``full`` does.
    """

    learner_alone_trials: int = 100  # a success rate to within a few points
    learner_alone_duration: float = 8.0  # as the state-based learner-alone check
    auroc_runs: int = 24  # x 200 ticks on each side: thousands of samples per AUROC
    uncertainty_window: float = 1.0  # the object stays; the first second is the hand-over's
    seed: int = 777
    compare_sampling: bool = False

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        owner = "VisionEvaluationConfig"
        check_count(owner, learner_alone_trials=self.learner_alone_trials)
        check_count(owner, minimum=2, auroc_runs=self.auroc_runs)
        check_positive(
            owner,
            learner_alone_duration=self.learner_alone_duration,
            uncertainty_window=self.uncertainty_window,
        )


@dataclasses.dataclass
class DaggerConfig:
    """Where the DAgger rounds' learner drives (Ross, Gordon & Bagnell 2011), for either learner.

    Each round the current learner drives alone from the task's hanging starts; the expert
    labels every state it visited (``DdpMpcController.label_states``: the same warm-started
    receding-horizon solves as in closed loop); the frames of those states are rendered and
    stacked as in the loop; the learner refits on all data so far (how many rounds and how
    they refit is the learner's own setting). A cloned learner drifts into states the
    demonstrations never show; this shows it what the expert does there.

    Attributes:
        episodes: Learner episodes per round.
        duration: Their length (s).
        seed: Seed of the rounds' starts and masks (disjoint from the checks' and CEM's).
    """

    episodes: int = 40  # x 400 ticks: 16k visited states per round
    duration: float = 8.0  # the learner-alone check's length: swing-up plus holding
    seed: int = 31337

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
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


@dataclasses.dataclass
class EndToEndLearnerConfig:
    """The end-to-end camera learner: a DropoutVGG clones the expert's force from the frames
    (the paper's heteroscedastic loss), its weights picked by closed-loop selection, then
    expert-relabelled DAgger rounds refit it.

    Attributes:
        network: The DropoutVGG.
        training: The behaviour-cloning fit.
        selection: How the fit and each refit pick their weights.
        dagger_rounds: DAgger rounds (0: behaviour cloning only).
        dagger_training: Each round's refit (from the previous weights, so few epochs).
        auxiliary_state: ``True``: the network is fitted on the simulator's state
            (``[x, xdot, sin theta, cos theta, thetadot]``, the perception's targets) beside
            the force, and read for the force alone (``AuxiliaryTargetPolicy``). The force
            labels alone hardly teach the trunk the pole's angular rate; the state does.
    """

    network: VisionNetworkConfig = dataclasses.field(default_factory=VisionNetworkConfig)
    training: TrainingConfig = dataclasses.field(
        default_factory=lambda: TrainingConfig(
            batch_size=64,
            max_epochs=30,
            learning_rate=1e-3,
            patience=6,
            observation_normalization="global",
            memory_format="channels_last",
            snapshot_interval=2,
        )
    )  # CNN epochs are costly on CPU: small batches (more steps per second), early stopping;
    # images are normalised globally; snapshots every 2 epochs for the closed-loop selection;
    # NHWC, where this CPU's convolutions and pooling are faster
    selection: CheckpointSelectionConfig = dataclasses.field(
        default_factory=CheckpointSelectionConfig
    )
    dagger_rounds: int = 1  # one round of 40 episodes: about 9 minutes with its selection
    dagger_training: TrainingConfig = dataclasses.field(
        default_factory=lambda: TrainingConfig(
            batch_size=64,
            max_epochs=8,
            learning_rate=5e-4,
            patience=3,
            observation_normalization="global",
            memory_format="channels_last",
            snapshot_interval=2,
        )
    )  # fine-tuning: the weights start from the last round
    auxiliary_state: bool = False  # the paper's network learns from the force alone

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        check_count("EndToEndLearnerConfig", minimum=0, dagger_rounds=self.dagger_rounds)
        self.network.validate("EndToEndLearnerConfig.network")
        self.selection.validate()
        self.training.validate()
        self.dagger_training.validate()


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

    The refit needs no expert: every rendered frame has its state, so the learner's own visits
    are labelled for free, and its perception errors are worst there. The perception is trained
    with the faithful heteroscedastic loss (Stirn et al. 2023: ``TrainingConfig.loss =
    "faithful"`` with ``DropoutVGGConfig.faithful_variance``): the mean gets a squared error's
    gradient and the variance is fitted on the same features through a stop-gradient, so the
    variance's gradient cannot reshape the features that read the pole's rate. The measured
    reasons for these settings are in ``docs/decisions.md``.

    Attributes:
        network: The perception's ``DropoutVGG`` (its output is the 5 state features).
        training: The perception's fit on the demonstration frames.
        controller_hidden_sizes: Hidden layers of the controller ``BayesianMLP``.
        controller_training: The controller's fit (demonstration states -> expert force).
        dagger_rounds: Perception refits on the learner's visits.
        dagger_training: Each refit (from the last weights and scaling, so few epochs).
        controller_init_dropout_p: The controller's initial drop probability.
        ensemble_size: Perceptions trained from different seeds on the same frames, and
            each refit in every round: with more than one the perception is a
            ``PerceptionEnsemble`` (a Monte-Carlo draw is a member and its dropout masks).
        dagger_replay: What each refit trains on. ``None``: every frame so far (the
            demonstrations' and every round's visits). A number ``r``: the round's own visits
            and ``r`` times as many frames drawn without replacement (seeded by the round)
            from the earlier ones, so a refit's cost follows the round's visits instead of
            growing with every round, and the new visits weigh as much as all before them.
        novelty_dims: Principal directions of the training stacks' trunk features the
            policy's ``FeatureNovelty`` keeps, fitted after the last round (0: no novelty;
            ``PolicyConfig.uncertainty_of = "novelty"`` needs one).
        novelty_rows: At most this many training stacks, evenly spaced, enter that fit.
    """

    network: VisionNetworkConfig = dataclasses.field(
        default_factory=lambda: VisionNetworkConfig(
            convs_per_block=1, input_dropout=False, faithful_variance=True
        )
    )  # no dropout on the input frames (it hides their motion); one conv per block reads the
    # rate as well as two at half the first block's cost
    training: TrainingConfig = dataclasses.field(
        default_factory=lambda: TrainingConfig(
            batch_size=64,
            max_epochs=6,
            learning_rate=3e-3,
            patience=6,
            observation_normalization="global",
            memory_format="channels_last",
            learning_rate_schedule="one_cycle",
            loss="faithful",
        )
    )  # 6 one-cycle epochs: about 2 minutes on 2 cores; validation NLL still falls at the end;
    # NHWC: a step takes 0.73-0.96 of the NCHW one (safe-mpc-benchmark --sections vision_training)
    controller_hidden_sizes: list[int] = dataclasses.field(default_factory=lambda: [256, 256])
    controller_training: TrainingConfig = dataclasses.field(
        default_factory=lambda: TrainingConfig(
            batch_size=256,
            max_epochs=120,
            learning_rate=2e-3,
            patience=25,
            observation_normalization="per_feature",
            learning_rate_schedule="one_cycle",
        )
    )  # the state-based job's recipe, shorter (about 1.4 s per epoch), with a one-cycle rate:
    # at a constant rate the closed loop still improved at the last epoch. At 1024 states a
    # step and twice the rate it fits in half the time, but the hybrid loop got worse: the
    # expert, handed over 0.03 s after the object, failed 1 of 25, and no switch certified
    dagger_rounds: int = 3
    dagger_training: TrainingConfig = dataclasses.field(
        default_factory=lambda: TrainingConfig(
            batch_size=64,
            max_epochs=3,
            learning_rate=1.5e-3,
            patience=3,
            observation_normalization="global",
            memory_format="channels_last",
            learning_rate_schedule="one_cycle",
            loss="faithful",
        )
    )  # few epochs from the last weights: a refit adds the learner's visits, it does not restart
    # (two: the learner drove alone 97/100, AUROC 0.964, and the paper's CEM learned a threshold
    # that failed 2 of 25)
    controller_init_dropout_p: float = 0.1  # concrete dropout learns the rates from here
    ensemble_size: int = 5  # dropout masks read a novel object alike; differently
    # initialised members read it differently, and their disagreement is the signal
    dagger_replay: float | None = None  # every frame so far
    novelty_dims: int = 128  # AUROC of a novel object: 0.979 (64: 0.975) against 0.931 for the
    # state's epistemic variance (12 closed-loop runs of the default learner)
    novelty_rows: int = 16_384  # of about 62,000 stacks; the trunk's pass over them costs ~30 s

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        owner = "PerceptionLearnerConfig"
        check_count(owner, ensemble_size=self.ensemble_size)
        check_count(owner, minimum=0, novelty_dims=self.novelty_dims)
        check_count(owner, novelty_rows=self.novelty_rows)
        if self.novelty_dims and self.novelty_rows <= self.novelty_dims:
            raise ValueError(
                f"{owner}.novelty_rows ({self.novelty_rows}) must exceed novelty_dims "
                f"({self.novelty_dims})"
            )
        check_count(owner, minimum=0, dagger_rounds=self.dagger_rounds)
        if not self.controller_hidden_sizes:
            raise ValueError(f"{owner}.controller_hidden_sizes must name at least one layer")
        for index, width in enumerate(self.controller_hidden_sizes):
            check_count(owner, **{f"controller_hidden_sizes[{index}]": width})
        check_probability(owner, controller_init_dropout_p=self.controller_init_dropout_p)
        if self.dagger_replay is not None:
            check_positive(owner, dagger_replay=self.dagger_replay)
        self.network.validate(f"{owner}.network")
        for training in (self.training, self.controller_training, self.dagger_training):
            training.validate()


def vision_deployable() -> DeployableConfig:
    """The camera job's deployable switch: learned over the novel object and a cart-mass
    change, evaluated on those and on a pole-mass change and a late object it was not learned
    on. Sized for the job's default run (each camera rollout renders every tick): 20 trials per
    family for the two arms the safety verdict compares (the expert alone and the deployable
    switch) and the first 8 of them for every other arm, on the paper study's trial seeds (its
    arms on the novel object are the same rollouts, run once), 60 + 60 calibration trials,
    and a 0.05 tolerance (the smallest risk that 60 failure-free trials certify at delta
    0.05: 0.95^60 = 0.046). The named config ``full`` has 50 trials, 200 + 200 calibration
    trials and the 0.02 tolerance."""
    families = [
        FamilyConfig("novel object", novel_object=True, weight=1.0),  # the paper's scenario
        FamilyConfig("cart_mass=0.1", {"cart_mass": 0.1}, weight=1.0),  # the state job's hardest
        FamilyConfig("pole_mass=0.3", {"pole_mass": 0.3}),  # another parameter, held out
        FamilyConfig(  # another time: the object appears while balancing
            "novel object late", novel_object=True, disturbance_time_range=[2.0, 3.0]
        ),
    ]
    return DeployableConfig(
        families=families,
        objective=ObjectiveConfig(name="constrained", tolerance=0.05),
        trials=8,
        safety_trials=20,
        seed=ThresholdEvaluationConfig.seed,
        environments_per_episode=3,
        certification=CertificationConfig(
            trials=60, confirmation_trials=60, ladder_factors=[0.25, 0.5, 1.0]
        ),  # CEM learns at its objective's 5 % tolerance; 60 failure-free trials need less
        detection_trials=8,
        rules=SwitchingRulesConfig(fixed_threshold=3.0, conformal_episodes=20),
        switch_loop="surprise",  # the forecast loops need a state estimate
    )  # DropoutDAgger's fixed threshold: the middle of this job's grid (1 / 3 / 10)


def vision_learner() -> PerceptionLearnerConfig:
    """The camera job's default learner: the perception recipe with 2 ensemble members (fitted
    side by side, one per core), 6 one-cycle epochs and 3 perception-DAgger rounds of 3
    epochs, each refit on the round's visits and as many earlier frames (``full``: 5 members,
    every refit on all frames so far); the controller 120 one-cycle epochs."""
    return PerceptionLearnerConfig(ensemble_size=2, dagger_rounds=3, dagger_replay=1.0)


@dataclasses.dataclass
class CartPoleVisionConfig:
    """The whole vision reproduction. Defaults are the experiment's embedded config, sized to
    run from nothing in 30 minutes on two cores; the named config ``full`` (in
    ``diagrams/scenarios/cartpole_vision.yaml``) has the full-size training and studies.

    Attributes:
        output_dir: Where everything is written.
        demonstrations: Expert DART demonstrations (states; rendered afterwards).
        heldout: Held-out demonstrations (another seed) for RMSE, coverage and the CEM start.
        camera: The camera and the frame stack.
        training_subsample: Train on every n-th demonstration tick.
        learner: A typed variant (YAML tag ``!PerceptionLearnerConfig``, the default: a
            DropoutVGG perception of the state and a Bayesian MLP controller, perception DAgger;
            or ``!EndToEndLearnerConfig``: the DropoutVGG clones the expert's force).
        dagger: Where the DAgger rounds' learner drives (both learners).
        training_seed: Seed of initialisation, split, shuffling and masks.
        policy: The learner system; ``sampling`` picks full MC, the fast head-only scheme or
            the deterministic pass (``"mean"``, with the features' novelty),
            ``uncertainty_of`` the force's or the state estimate's variance (``"state"``
            needs a ``PerceptionLearnerConfig``) or the features' novelty.
        switch: Which of the policy's variances the threshold is compared with (the
            threshold and arming time are set per rollout).
        control_period: The loop's period (s): the expert's, the policy's, the switch's and
            the frame stack's (each box's own ``period`` is set from it).
        mpc: The expert.
        simulator: Drake's integrator settings (Gym's explicit Euler at 0.02 s).
        plant: The cart-pole; its ``force_limit`` is every box's force bound.
        novel_objects: Where the novel objects are drawn from.
        cem: Algorithm 2's settings (the disturbance window, T).
        evaluation: The arms (trials, grid, sweep) as in the fully observable job; the grid
            in the switching signal's unit.
        checks: Learner alone, AUROC.
        deployable: One switch learned over the object and a mass change, certified and
            compared with the peers' rules (``diagrams.algorithms.deployable``).
        expert_knows_disturbance: The paper study's expert gets a changed plant parameter at
            ``t'`` (the deployable study's expert is ``deployable.expert_model``).
        workers: Rollout and rendering processes (results do not depend on it).
        training_threads: Torch threads for training (a config value, not ``workers``:
            floating-point reductions depend on the thread count, results must not).
        training_processes: Perception members fitted at once, each in its own process on
            one torch thread (``diagrams.experiments.vision.members``); 1: one after another
            on ``training_threads``. A config value for the same reason.
        training_device: Where the networks train (``systems.learning.devices``: ``"auto"``
            is CUDA where present, else the CPU; ``"cpu"``, ``"cuda"``, ``"cuda:N"``). The
            loop runs them on the CPU; results differ between devices, and the CPU's are the
            published ones. ``--device`` sets it.
        reuse: Reuse the demonstrations and the trained network when their configs match.
        replays: Write ``replay_<name>.html`` (``diagrams.reports.replays``) for three of the
            novel-object scenario's evaluation trials, the object shown.
    """

    output_dir: str = "results/cartpole_vision"
    demonstrations: DemonstrationConfig = dataclasses.field(
        default_factory=DemonstrationConfig
    )  # the state-based job's DART runs: 150 episodes, 60k frames
    heldout: DemonstrationConfig = dataclasses.field(
        default_factory=lambda: DemonstrationConfig(episodes=15, seed=1)
    )  # 6k held-out frames from another seed
    camera: CameraObservationConfig = dataclasses.field(
        default_factory=lambda: CameraObservationConfig(
            frames=4, frame_interval=4, pole_radius=0.08, height=0.1, fov_y_degrees=34.0
        )
    )  # 4 frames 0.08 s apart: the stack spans 0.24 s, so sub-pixel motion adds up (a plain
    # CNN read thetadot near upright with R^2 0.75 from it, 0.64 with 0.04 s spacing). Level
    # with the pivot, +-2.75 m of rail (the track's +-2.4 m and the cart) fill the 64 px, and
    # the pole is drawn 0.16 m thick (~2 px): held-out NLL 2.09 after 14 epochs against 2.15
    # with the default view and a 0.08 m pole
    training_subsample: int = 2  # ticks 0.02 s apart are near duplicates
    learner: PerceptionLearnerConfig | EndToEndLearnerConfig = dataclasses.field(
        default_factory=vision_learner
    )  # the perception learner drives alone far more reliably than the end-to-end one
    dagger: DaggerConfig = dataclasses.field(default_factory=DaggerConfig)
    training_seed: int = 0
    policy: PolicyConfig = dataclasses.field(
        default_factory=lambda: PolicyConfig(
            num_samples=32, sampling="mean", uncertainty_of="novelty"
        )
    )  # The switch reads how novel the perception's trunk features are: the head's dropout
    # draws agree on some frames with an object (the state's epistemic variance separated
    # them with AUROC 0.931), the features leave the training subspace (0.979); the force's
    # variance is dominated by the swing-up's (aleatoric) spread. No sample feeds that signal,
    # so the force is the deterministic pass (every dropout off, the mean approximation of MC
    # dropout): a decision costs the trunk and one head pass. K = 32 is the other schemes'
    # (compare_sampling)
    switch: SwitchConfig = dataclasses.field(
        default_factory=lambda: SwitchConfig(uncertainty="epistemic")
    )  # the object is novel input, not label noise (with uncertainty_of "state": the
    # perception's aleatoric variance is largest in the swing-up, before any object)
    control_period: float = 0.02  # 50 Hz: the paper's 40-60 Hz band, and Gym's tau
    mpc: MpcConfig = dataclasses.field(default_factory=lambda: MpcConfig(catch_guess_ticks=2))
    # a hand-over while the learner balances: the other guesses can turn the pole a full
    # circle (5 of 12 late-object trials failed so, under every switching rule)
    simulator: SimulatorConfig = dataclasses.field(default_factory=gym_simulator_config)
    plant: CartPoleParams = dataclasses.field(default_factory=CartPoleParams)
    novel_objects: NovelObjectConfig = dataclasses.field(default_factory=NovelObjectConfig)
    cem: CemConfig = dataclasses.field(
        default_factory=lambda: CemConfig(
            disturbance_time_range=[0.5, 2.0], environments_per_episode=4, episodes=6
        )
    )  # the object may appear during the swing-up or once balancing; 6 episodes (full: 8)
    # of 10 thresholds. 4 shared environments
    # per threshold (full: 8; with 4 and an earlier learner, CEM once settled where the
    # evaluation's mean reward was below expert-only's: the paper's reward is noisy here)
    evaluation: ThresholdEvaluationConfig = dataclasses.field(
        default_factory=lambda: ThresholdEvaluationConfig(
            grid=[1.0, 3.0, 10.0], trials=25, sweep_points=4, sweep_trials=8
        )
    )  # the state job's arms; its grid (0.3 / 3 / 30 N^2) moved to the switching signal's
    # range: the feature novelty's median is about 0.7 without an object and 5-6 after one
    checks: VisionEvaluationConfig = dataclasses.field(
        default_factory=lambda: VisionEvaluationConfig(auroc_runs=12)
    )
    deployable: DeployableConfig = dataclasses.field(default_factory=vision_deployable)
    expert_knows_disturbance: bool = True  # as the state job: the expert has the plant's model
    workers: int = 2  # this machine's cores
    training_threads: int = 2  # this machine's cores
    training_processes: int = 2  # two one-thread fits do more per second than one two-thread fit
    training_device: str = "auto"
    reuse: bool = True
    replays: bool = True  # Meshcat replays of a hand-over, the learner alone, the expert alone

    def validate(self) -> None:
        """Writes the loop's period and force limit into the boxes, then raises ValueError
        naming the first bad field (this config's and its parts')."""
        owner = "CartPoleVisionConfig"
        check_positive(owner, control_period=self.control_period)
        check_config_tree(self, owner)
        self.demonstrations.validate()
        self.heldout.validate()
        self.novel_objects.validate()
        share_loop_settings(
            self,
            "CartPoleVisionConfig",
            {
                "control_period": ["mpc.period", "policy.period", "switch.period", "camera.period"],
                "plant.force_limit": [
                    "mpc.force_limit",
                    "policy.force_limit",
                    "switch.force_limit",
                ],
            },
        )
        subsample = self.training_subsample
        if int(subsample) != subsample or subsample < 1:
            raise ValueError(
                f"CartPoleVisionConfig.training_subsample must be an integer >= 1, got {subsample}"
            )
        check_count(owner, training_threads=self.training_threads)
        check_count(owner, training_processes=self.training_processes)
        resolve_device(self.training_device, f"{owner}.training_device")
        self.learner.validate()
        self.policy.validate()
        self.switch.validate()
        perception = isinstance(self.learner, PerceptionLearnerConfig)
        source = self.policy.uncertainty_of
        if source in ("state", "novelty") and not perception:
            raise ValueError(
                f"CartPoleVisionConfig.policy.uncertainty_of {source!r} needs a "
                "PerceptionLearnerConfig learner (the end-to-end learner has no state "
                "estimate and no fitted novelty): use 'control'"
            )
        if source == "novelty" and not self.learner.novelty_dims:
            raise ValueError(
                "CartPoleVisionConfig.policy.uncertainty_of 'novelty' needs "
                "learner.novelty_dims >= 1 (a fitted FeatureNovelty)"
            )
        self.camera.validate()
        self.dagger.validate()
        self.checks.validate()
        self.evaluation.validate()
        self.cem.validate()
        self.plant.validate()
        self.mpc.validate()
        if self.deployable.enabled:
            self.deployable.validate(CartPoleTask.parameter_names)
