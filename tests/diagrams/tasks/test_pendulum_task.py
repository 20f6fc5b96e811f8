"""A second task on the generic core: Drake's pendulum through the expert, hybrid loop and CEM."""

import functools
import math

import numpy as np
import pytest
import torch
from pydrake.autodiffutils import ExtractGradient, InitializeAutoDiff
from pydrake.examples import PendulumParams, PendulumPlant
from pydrake.symbolic import Expression

from diagrams.algorithms.cem import CemConfig, initial_distribution, run_cem
from diagrams.algorithms.threshold import rollout_score
from diagrams.builders import MakeClosedLoopDiagram
from diagrams.disturbances import ParameterChangeFamily, PlantParameterChange
from diagrams.hybrid import MakeHybridRollout
from diagrams.runtime.pool import RolloutPool
from diagrams.tasks.base import Task
from diagrams.tasks.pendulum import (
    ANGLE_INDICES,
    TORQUE_LIMIT,
    PendulumTask,
    pendulum_mpc_config,
    pendulum_switch_config,
    wrap_angle,
)
from systems.control.mpc import DdpMpcController
from systems.learning import (
    BayesianMLPConfig,
    TrainingConfig,
    load_checkpoint,
    mc_predict,
    save_checkpoint,
    train_bayesian_policy,
)
from systems.observation import angle_features
from systems.plants.model import DynamicsModel
from systems.plants.pendulum import PendulumModel, pendulum_dynamics_floats
from systems.policy import PolicyConfig

HEAVY = {"mass": 1.5}
"""The disturbance: the pendulum's mass grows by half at ``t'``."""

DISTURBANCE_WINDOW = [0.2, 0.6]
"""``t'`` is uniform in this window (s)."""

POLICY = PolicyConfig(num_samples=16, force_limit=TORQUE_LIMIT)
"""The learner's settings: few MC samples, the task's torque limit."""


def test_model_and_task_satisfy_the_protocols():
    model, task = PendulumModel(), PendulumTask()
    assert isinstance(model, DynamicsModel) and isinstance(task, Task)
    np.testing.assert_array_equal(model.default_parameters(), PendulumParams().CopyToVector())
    model.check_parameters({"damping": 0.0, "mass": 2.0})
    for bad, match in (({"mass": 0.0}, "mass"), ({"damping": -0.1}, "damping"), ({"m": 1}, "m")):
        with pytest.raises(ValueError, match=match):
            model.check_parameters(bad)
    plant = task.make_plant()
    context = plant.CreateDefaultContext()
    task.set_plant_parameters(plant, context, HEAVY)
    assert plant.get_parameters(context).mass() == 1.5
    with pytest.raises(ValueError, match="unknown pendulum parameter"):
        task.set_plant_parameters(plant, context, {"cart_mass": 1.0})


def test_float_dynamics_is_bit_identical_to_the_drake_plant():
    plant = PendulumPlant()
    context = plant.CreateDefaultContext()
    rng = np.random.default_rng(0)
    model = PendulumModel()
    for _ in range(50):
        state, control = rng.uniform(-8.0, 8.0, 2), rng.uniform(-3.0, 3.0, 1)
        parameters = rng.uniform([0.5, 0.2, 0.0, 5.0], [2.0, 1.0, 1.0, 12.0])
        context.SetContinuousState(state)
        context.get_mutable_numeric_parameter(0).SetFromVector(parameters)
        plant.get_input_port().FixValue(context, control)
        expected = plant.EvalTimeDerivatives(context).CopyToVector()
        got = pendulum_dynamics_floats(state.tolist(), control.tolist(), parameters.tolist())
        assert got == expected.tolist()
        np.testing.assert_array_equal(model.dynamics(state, control, parameters), expected)
    states, controls = rng.normal(size=(2, 3, 4)), rng.normal(size=(1, 3, 4))
    batch = model.dynamics(states, controls, model.default_parameters())
    assert batch.shape == (2, 3, 4)
    one = model.dynamics(states[:, 1, 2], controls[:, 1, 2], model.default_parameters())
    np.testing.assert_allclose(batch[:, 1, 2], one, rtol=1e-14)


def test_autodiff_jacobian_matches_a_central_difference():
    model = PendulumModel()
    parameters = model.default_parameters()
    rng = np.random.default_rng(1)
    knots = 6
    values = np.concatenate([rng.uniform(-4.0, 4.0, (2, knots)), rng.uniform(-2, 2, (1, knots))])
    # As the DDP solver seeds them: variable i of knot k has derivative index i.
    seed = np.repeat(np.eye(3), knots, axis=0)
    z = InitializeAutoDiff(values.reshape(-1, 1), seed).reshape(3, knots)
    xdot = model.dynamics(z[:2], z[2:], parameters)
    assert xdot.shape == (2, knots) and xdot.dtype == object
    jacobian = ExtractGradient(xdot.reshape(-1, 1)).reshape(2, knots, 3)
    step = 1e-6
    for knot in range(knots):
        point = values[:, knot]
        float_xdot = model.dynamics(point[:2], point[2:], parameters)
        np.testing.assert_array_equal([v.value() for v in xdot[:, knot]], float_xdot)
        for variable in range(3):
            up, down = point.copy(), point.copy()
            up[variable] += step
            down[variable] -= step
            difference = (
                model.dynamics(up[:2], up[2:], parameters)
                - model.dynamics(down[:2], down[2:], parameters)
            ) / (2 * step)
            np.testing.assert_allclose(jacobian[:, knot, variable], difference, atol=1e-7)


def test_autodiff_parameters_give_the_derivative_with_respect_to_them():
    model = PendulumModel()
    parameters = model.default_parameters()
    state, control = np.array([0.7, -1.2]), np.array([0.5])
    seeded = InitializeAutoDiff(parameters.reshape(-1, 1)).reshape(-1)
    gradient = ExtractGradient(model.dynamics(state, control, seeded))
    step = 1e-6
    for index in range(4):
        up, down = parameters.copy(), parameters.copy()
        up[index] += step
        down[index] -= step
        difference = (model.dynamics(state, control, up) - model.dynamics(state, control, down)) / (
            2 * step
        )
        np.testing.assert_allclose(gradient[:, index], difference, atol=1e-7)


def test_expert_swings_the_pendulum_up_and_holds_it():
    task = PendulumTask()
    loop = MakeClosedLoopDiagram(task, DdpMpcController(PendulumModel(), pendulum_mpc_config()))
    simulator = loop.create_simulator(task.draw_start(np.random.default_rng(0)))
    simulator.AdvanceTo(5.0)
    logs = loop.logs(simulator.get_context())
    upright = np.abs(wrap_angle(logs["state"][:, 0] - math.pi)) < math.radians(15.0)
    assert task.is_success(logs["state"][-1])
    assert np.all(upright[logs["time"] >= 3.0])  # up within 3 s, and held
    assert not upright[0] and np.max(np.abs(logs["control"])) <= TORQUE_LIMIT
    assert np.ptp(logs["control"]) == pytest.approx(2 * TORQUE_LIMIT)  # it pumps at the limit


def collect_expert_samples(task: PendulumTask, starts: list, duration: float):
    """Runs the expert from each start and returns ``(observations, controls)``.

    Args:
        task: The pendulum task.
        starts: Initial states ``[theta, thetadot]``.
        duration: Seconds per episode.

    Returns:
        ``[sin theta, cos theta, thetadot]`` at every control tick ``(S, 3)`` and the expert's
        torque there ``(S, 1)``.
    """
    loop = MakeClosedLoopDiagram(task, DdpMpcController(task.expert_model(), pendulum_mpc_config()))
    observations, controls = [], []
    for start in starts:
        simulator = loop.create_simulator(start)
        simulator.AdvanceTo(duration)
        logs = loop.logs(simulator.get_context())
        count = logs["control"].size
        observations.append(angle_features(logs["state"][:count], ANGLE_INDICES))
        controls.append(logs["control"][:, None])
    return np.concatenate(observations), np.concatenate(controls)


def build_pendulum_rollout(checkpoint: str, task: PendulumTask | None = None):
    """The pendulum's hybrid rollout of the policy saved at ``checkpoint``.

    Args:
        checkpoint: A ``save_checkpoint`` file of the learner.
        task: The task (default ``PendulumTask()``).
    """
    model, _ = load_checkpoint(checkpoint)
    return MakeHybridRollout(
        PendulumTask() if task is None else task,
        model,
        POLICY,
        pendulum_mpc_config(),
        pendulum_switch_config(),
    )


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny policy trained on four expert episodes: ``(checkpoint path, observations)``."""
    task = PendulumTask()
    rng = np.random.default_rng(0)
    starts = [task.draw_start(rng), task.draw_start(rng)]
    starts += [np.array([rng.uniform(-math.pi, math.pi), rng.uniform(-4, 4)]) for _ in range(2)]
    observations, controls = collect_expert_samples(task, starts, 4.0)
    assert observations.shape == (800, 3) and np.max(np.abs(controls)) <= TORQUE_LIMIT
    result = train_bayesian_policy(
        BayesianMLPConfig(input_dim=3, output_dim=1, hidden_sizes=(16, 16)),
        observations,
        controls,
        TrainingConfig(max_epochs=5, patience=5),
        seed=0,
        progress=False,
    )
    path = tmp_path_factory.mktemp("pendulum") / "policy.pt"
    save_checkpoint(path, result.model)
    return str(path), observations


class RecordingModel(PendulumModel):
    """A ``PendulumModel`` that records the mass of every parameter vector it plans with."""

    def __init__(self) -> None:
        super().__init__()
        self.masses: list[float] = []

    def dynamics(self, state, control, parameters):
        """``PendulumModel.dynamics``, recording ``parameters[0]`` where it has a value (not
        while the Jacobians are derived symbolically)."""
        if not isinstance(parameters[0], Expression):
            self.masses.append(float(parameters[0]))
        return super().dynamics(state, control, parameters)

    def float_dynamics(self, state, control, parameters):
        """``PendulumModel.float_dynamics`` (the rollouts), recording ``parameters[0]``."""
        self.masses.append(float(parameters[0]))
        return super().float_dynamics(state, control, parameters)


class RecordingTask(PendulumTask):
    """``PendulumTask`` whose expert plans with a ``RecordingModel``."""

    def expert_model(self) -> RecordingModel:
        """A fresh ``RecordingModel``."""
        return RecordingModel()


def test_informed_expert_takes_over_at_the_mass_change_and_recovers(trained):
    rollout = build_pendulum_rollout(trained[0], RecordingTask())
    rollout.expert.model.masses.clear()  # the constructor's warm-up iteration is not a plan
    change = PlantParameterChange(0.4, HEAVY, expert_knows=True)
    start = rollout.task.draw_start(np.random.default_rng(3))
    result = rollout.run(start, 5.0, threshold=0.0, disturbance=change)
    assert change.time <= result.handover_time <= change.time + 0.02 + 1e-9
    assert result.success and result.learner_steps_after_disturbance == 0
    # The expert idled until t' and then planned with the new mass only.
    assert rollout.expert.statistics.idle_ticks == 20
    assert rollout.expert.model.masses and set(rollout.expert.model.masses) == {1.5}
    # The plant's mass changed at t': each logged explicit Euler step matches the model with
    # the nominal mass before t' and the heavy one from t' on.
    logs, model = result.logs, PendulumModel()
    heavy = model.default_parameters()
    heavy[0] = 1.5
    for k, time in enumerate(logs["time"][:-1]):
        parameters = heavy if time >= change.time - 1e-9 else model.default_parameters()
        xdot = model.dynamics(logs["state"][k], logs["control"][k : k + 1], parameters)
        np.testing.assert_allclose(logs["state"][k + 1], logs["state"][k] + 0.02 * xdot, 1e-12)


def test_one_cem_episode_of_the_threshold_study(trained):
    checkpoint, observations = trained
    model, _ = load_checkpoint(checkpoint)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        uncertainty = mc_predict(model, torch.as_tensor(observations, dtype=torch.float32), 16)
    config = CemConfig(
        episodes=1,
        rollouts_per_episode=3,
        environments_per_episode=1,
        elite_count=2,
        min_successes=0,
        duration=4.0,
        disturbance_time_range=DISTURBANCE_WINDOW,
    )
    mu0, sigma0 = initial_distribution(uncertainty.total.numpy()[:, 0], config.initial_quantiles)
    family = ParameterChangeFamily(tuple(HEAVY.items()), True)
    with RolloutPool(functools.partial(build_pendulum_rollout, checkpoint), 1) as pool:
        history = run_cem(
            rollout_score(pool, family, DISTURBANCE_WINDOW, config.duration),
            config,
            mu0,
            sigma0,
            progress=False,
        )
    assert len(history["episodes"]) == 1
    episode = history["episodes"][0]
    assert len(episode["thresholds"]) == 3 and all(t > 0 for t in episode["thresholds"])
    assert len(episode["rewards"]) == 3 and all(math.isfinite(r) for r in episode["rewards"])
    assert math.isfinite(history["mu"]) and history["sigma"] > 0
