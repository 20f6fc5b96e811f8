"""BayesianPolicy and the full hybrid loop: MC decisions, seeding, NaN safety, expert idling."""

import math

import numpy as np
import pytest
import torch
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem

from diagrams.disturbances import PlantParameterChange
from diagrams.hybrid import MakeHybridRollout
from diagrams.tasks.cartpole import CartPoleTask, state_to_observation
from systems.control.mpc import MpcConfig
from systems.learning import BayesianMLP, mc_predict, mc_predict_head
from systems.policy import BayesianPolicy, PolicyConfig
from systems.switch import SwitchConfig


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    network = BayesianMLP(5, 1, hidden_sizes=(32, 32))
    network.eval()
    return network


def test_state_to_observation_uses_sin_and_cos():
    observation = state_to_observation(np.array([[1.0, 2.0, math.pi / 2, 3.0]]))
    np.testing.assert_allclose(observation, [[1.0, 2.0, 1.0, 0.0, 3.0]], atol=1e-15)


class ConstantObservation(LeafSystem):
    def __init__(self, value):
        super().__init__()
        self.DeclareVectorOutputPort("observation", 5, lambda c, o: o.SetFromVector(value))


def simulate_policy(model, observation, seed, config=None):
    builder = DiagramBuilder()
    source = builder.AddSystem(ConstantObservation(observation))
    policy = builder.AddSystem(BayesianPolicy(model, 5, config or PolicyConfig(num_samples=50)))
    builder.Connect(source.get_output_port(), policy.get_observation_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    policy.set_seed(policy.GetMyMutableContextFromRoot(simulator.get_mutable_context()), seed)
    simulator.AdvanceTo(0.01)  # one decision, at t = 0
    context = policy.GetMyContextFromRoot(simulator.get_context())
    control = policy.GetOutputPort("control").Eval(context)[0]
    uncertainty = policy.GetOutputPort("uncertainty").Eval(context).copy()
    return control, uncertainty


def test_decision_is_the_seeded_batched_mc_prediction(model):
    observation = np.array([0.1, -0.2, 0.3, 0.95, 0.5])
    control, uncertainty = simulate_policy(model, observation, seed=7)
    torch.manual_seed(7)
    expected = mc_predict(model, torch.tensor(observation[None], dtype=torch.float32), 50)
    assert control == pytest.approx(float(expected.mean[0, 0]), rel=1e-6)
    np.testing.assert_allclose(
        uncertainty,
        [
            float(expected.total[0, 0]),
            float(expected.epistemic[0, 0]),
            float(expected.aleatoric[0, 0]),
        ],
        rtol=1e-5,
    )
    assert uncertainty[1] > 0  # dropout sampling is on at run time
    assert uncertainty[0] == pytest.approx(uncertainty[1] + uncertainty[2], rel=1e-6)
    again, _ = simulate_policy(model, observation, seed=7)
    other, _ = simulate_policy(model, observation, seed=8)
    assert again == control and other != control


def test_non_finite_observation_gives_nan_control_and_infinite_uncertainty(model):
    control, uncertainty = simulate_policy(model, np.array([0.0, np.nan, 0.0, 1.0, 0.0]), 0)
    assert math.isnan(control) and np.all(np.isinf(uncertainty))


def test_mean_is_clipped_to_the_force_limit(model):
    huge = np.array([100.0, 100.0, 0.0, 1.0, 100.0])
    control, _ = simulate_policy(model, huge, 0, PolicyConfig(num_samples=5, force_limit=0.5))
    assert abs(control) <= 0.5


def test_bad_policy_config_raises_naming_the_field(model):
    with pytest.raises(ValueError, match="num_samples"):
        BayesianPolicy(model, 5, PolicyConfig(num_samples=0))
    with pytest.raises(ValueError, match="observation_shape"):
        BayesianPolicy(model, 5, observation_shape=(2, 2))
    with pytest.raises(ValueError, match="uncertainty_of"):
        BayesianPolicy(model, 5, PolicyConfig(uncertainty_of="force"))
    # A state-based MLP has no state estimate whose uncertainty could be reported.
    with pytest.raises(ValueError, match="uncertainty_of 'state' needs a model with a state"):
        BayesianPolicy(model, 5, PolicyConfig(uncertainty_of="state"))


def test_state_uncertainty_is_the_perceptions_summed_normalised_variance():
    from systems.learning import (
        BayesianMLPConfig,
        DropoutVGG,
        DropoutVGGConfig,
        NormalizedPolicy,
        PerceptionControlPolicy,
    )
    from systems.learning.perception_sampling import stacked_sampler

    torch.manual_seed(0)
    shape = (2, 16, 32)
    vgg = DropoutVGG(DropoutVGGConfig(input_shape=shape, output_dim=5, channels=(4, 8), hidden=16))
    label_std = torch.tensor([1.0, 2.0, 0.5, 0.5, 3.0])
    perception = NormalizedPolicy(
        vgg, torch.zeros(shape), torch.ones(shape), torch.zeros(5), label_std
    )
    controller = BayesianMLP(config=BayesianMLPConfig(input_dim=5, output_dim=1, hidden_sizes=(8,)))
    model = PerceptionControlPolicy(perception, controller).eval()
    size = int(np.prod(shape))
    observation = np.random.default_rng(0).random(size)
    schemes = {
        ("full", False): mc_predict,
        ("head", True): mc_predict_head,  # the reference pass, member after member
        ("head", False): lambda m, x, k: stacked_sampler(m)(x, k),  # the stacked one (default)
    }
    for (sampling, reference), predict in schemes.items():
        config = PolicyConfig(num_samples=16, sampling=sampling, uncertainty_of="state")
        policy = BayesianPolicy(model, size, config, shape, reference_sampling=reference)
        torch.manual_seed(3)
        control, uncertainty = policy.predict(observation)
        torch.manual_seed(3)
        expected = predict(
            model, torch.tensor(observation, dtype=torch.float32).reshape(1, *shape), 16
        )
        assert control == pytest.approx(float(expected.mean[0, 0]), rel=1e-5)
        state = expected.state
        np.testing.assert_allclose(
            uncertainty,
            [float(state.total.sum()), float(state.epistemic.sum()), float(state.aleatoric.sum())],
            rtol=1e-5,
        )
        assert uncertainty[1] > 0
        # In label-std units: the raw state samples' variance divided by label_std^2.
        assert uncertainty[0] == pytest.approx(uncertainty[1] + uncertainty[2], rel=1e-5)


class NanAfter(LeafSystem):
    """State -> observation, but nan from ``start`` on (a broken sensor)."""

    def __init__(self, start):
        super().__init__()
        self.start = start
        self.DeclareVectorInputPort("state", 4)
        self.DeclareVectorOutputPort("observation", 5, self._calc)

    def _calc(self, context, output):
        value = state_to_observation(self.get_input_port(0).Eval(context))
        if context.get_time() >= self.start:
            value[:] = np.nan
        output.SetFromVector(value)


def test_expert_idles_while_the_learner_drives(model):
    rollout = MakeHybridRollout(CartPoleTask(), model)
    result = rollout.run(np.array([0.0, 0.0, 0.1, 0.0]), 1.0)  # threshold inf: learner only
    assert result.expert_solves == 0
    assert rollout.expert.statistics.idle_ticks == 50
    assert np.all(result.logs["mode"] == 0.0) and math.isnan(result.handover_time)


def test_hand_over_at_a_set_time_gives_a_fresh_expert_control(model):
    rollout = MakeHybridRollout(CartPoleTask(), model)
    result = rollout.run(np.array([0.0, 0.0, 0.1, 0.0]), 2.0, threshold=0.0, arm_time=1.0)
    assert result.handover_time == pytest.approx(1.0)
    assert rollout.expert.statistics.idle_ticks == 50  # ticks 0 .. 0.98
    assert result.expert_solves == 50  # ticks 1.00 .. 1.98
    assert len(rollout.policy.decision_ms) == 51  # ticks 0 .. 1.00, then the learner idles
    k = int(round(1.0 / 0.02))
    assert result.logs["mode"][k - 1] == 0.0 and result.logs["mode"][k] == 1.0
    assert result.learner_share == 0.5  # no disturbance: every step counts, half on the learner
    assert result.steps_after_disturbance == 100


def test_nan_sensor_hands_over_and_never_reaches_the_plant(model):
    rollout = MakeHybridRollout(CartPoleTask(), model, observation=NanAfter(0.5))
    result = rollout.run(np.array([0.0, 0.0, 0.05, 0.0]), 2.0, threshold=math.inf, arm_time=100.0)
    assert result.handover_time == pytest.approx(0.52)  # the tick after the first nan decision
    assert np.all(np.isfinite(result.logs["control"]))
    assert np.all(np.isfinite(result.logs["state"]))


def test_reward_counts_learner_steps_after_the_disturbance(model):
    rollout = MakeHybridRollout(CartPoleTask(), model)
    result = rollout.run(
        np.array([0.0, 0.0, 0.05, 0.0]),
        2.0,
        threshold=0.0,
        disturbance=PlantParameterChange(time=1.0, values={"cart_mass": 0.5}),
    )
    assert result.steps_after_disturbance == 50
    assert result.learner_steps_after_disturbance == 0  # armed at t' with threshold 0
    assert result.reward == (100.0 if result.success else 0.0)
    fresh = rollout.loop.diagram.CreateDefaultContext()
    plant = rollout.loop.plant
    assert plant.get_parameters(plant.GetMyContextFromRoot(fresh))[0] == 1.0  # per rollout only


def test_episode_ends_as_a_failure_when_the_cart_leaves_the_rail(model):
    rollout = MakeHybridRollout(CartPoleTask(), model)
    # Start beyond the rail's end: the monitor stops the simulation at once.
    result = rollout.run(np.array([2.5, 3.0, 0.0, 0.0]), 2.0)
    assert not result.success
    assert result.logs["time"][-1] < 0.1
    assert result.reward == result.learner_steps_after_disturbance  # no success bonus
    kept = MakeHybridRollout(CartPoleTask(), model, terminate_early=False).run(
        np.array([2.5, 3.0, 0.0, 0.0]), 0.5
    )
    assert kept.logs["time"][-1] == pytest.approx(0.5)


@pytest.mark.parametrize(
    "boxes, named",
    [
        ({"policy": PolicyConfig(period=0.01)}, "policy.period = 0.01"),
        ({"mpc": MpcConfig(force_limit=8.0)}, "mpc.force_limit = 8.0"),
        ({"switch": SwitchConfig(period=0.04)}, "switch.period = 0.04"),
    ],
)
def test_the_hybrid_builder_refuses_boxes_that_disagree_on_the_loop(model, boxes, named):
    with pytest.raises(ValueError, match="must be one value") as error:
        MakeHybridRollout(CartPoleTask(), model, **boxes)
    assert named in str(error.value)
