"""A ``PlantParameterChange`` reaches the plant (and the expert's model, if it knows) at ``t'``.

Two levels: the disturbance's own ``configure`` / ``apply`` on the hybrid loop's context under a
Simulator, and ``HybridRollout.run``, whose trajectory must change after ``t'`` (and only
after) when a parameter changes.
"""

import math

import numpy as np
import pytest
import torch

from diagrams.disturbances import NoDisturbance, PlantParameterChange
from diagrams.expert_models import IdentifiedModel
from diagrams.hybrid import LEARNER, MakeHybridRollout
from diagrams.tasks.cartpole import CartPoleTask
from systems.learning import BayesianMLP
from systems.policy import PolicyConfig

NOMINAL = [1.0, 0.1, 0.5, 9.8]  # [cart_mass, pole_mass, pole_half_length, gravity], Gym's
LIGHT_CART = 0.3
DISTURBANCE_TIME = 0.3
START = np.array([0.05, 0.0, 0.1, 0.0])  # near upright: a light cart responds at once


@pytest.fixture(scope="module")
def rollout():
    """The project's boxes for the cart-pole: a small seeded MC-dropout policy, the DDP expert."""
    torch.manual_seed(0)
    network = BayesianMLP(5, 1, hidden_sizes=(16, 16)).eval()
    return MakeHybridRollout(CartPoleTask(), network, PolicyConfig(num_samples=4))


def parameters_after(rollout, disturbance, until):
    """Plant and expert parameters just before ``apply`` at ``t'`` and at ``until``.

    Runs the hybrid loop as ``HybridRollout.run`` does: configure, initialise, advance to
    ``t'``, apply, advance on.
    """
    loop = rollout.loop
    simulator = loop.create_simulator(START, initialize=False)
    context = simulator.get_mutable_context()
    disturbance.configure(loop, context)
    simulator.Initialize()
    simulator.AdvanceTo(disturbance.time)

    def read():
        plant_context = loop.plant.GetMyContextFromRoot(context)
        expert_context = loop.expert.GetMyContextFromRoot(context)
        return (
            loop.plant.get_parameters(plant_context).copy(),
            loop.expert.get_model_parameters(expert_context).copy(),
        )

    before = read()
    disturbance.apply(loop, context)
    simulator.AdvanceTo(until)
    return before, read()


@pytest.mark.parametrize("expert_knows", [True, False])
def test_apply_sets_the_plant_and_only_a_knowing_experts_model(rollout, expert_knows):
    change = PlantParameterChange(
        time=DISTURBANCE_TIME, values={"cart_mass": LIGHT_CART}, expert_knows=expert_knows
    )
    (plant_before, expert_before), (plant_after, expert_after) = parameters_after(
        rollout, change, DISTURBANCE_TIME + 0.1
    )
    np.testing.assert_array_equal(plant_before, NOMINAL)  # nothing changes before t'
    np.testing.assert_array_equal(expert_before, NOMINAL)
    # Only the named parameter changes, and it stays changed while the simulation goes on.
    np.testing.assert_array_equal(plant_after, [LIGHT_CART, *NOMINAL[1:]])
    expert_expected = [LIGHT_CART, *NOMINAL[1:]] if expert_knows else NOMINAL
    np.testing.assert_array_equal(expert_after, expert_expected)


def states_of(rollout, disturbance, duration=1.0):
    """``(time, state)`` logs of a learner-only run with ``disturbance`` (policy seed 3)."""
    result = rollout.run(START, duration, disturbance=disturbance, policy_seed=3)
    return result.logs["time"], result.logs["state"]


def test_run_applies_the_change_at_t_prime(rollout):
    # The reference changes the cart mass to its nominal value: the same interruption of the
    # integration at t' (which splits an Euler step) and no physical change.
    same = PlantParameterChange(time=DISTURBANCE_TIME, values={"cart_mass": 1.0})
    light = PlantParameterChange(time=DISTURBANCE_TIME, values={"cart_mass": LIGHT_CART})
    times, reference = states_of(rollout, same)
    light_times, changed = states_of(rollout, light)
    _, undisturbed = states_of(rollout, NoDisturbance(time=DISTURBANCE_TIME))
    count = min(len(reference), len(changed))
    np.testing.assert_array_equal(times[:count], light_times[:count])
    before = times[:count] <= DISTURBANCE_TIME
    assert before.sum() == 16  # ticks 0, 0.02, ..., 0.30
    # Up to t' all three runs are the same.
    np.testing.assert_array_equal(changed[:count][before], reference[:count][before])
    np.testing.assert_array_equal(undisturbed[: before.sum()], reference[: before.sum()])
    # After t' the light cart moves differently from the first tick on.
    gap = np.abs(changed[:count] - reference[:count]).max(axis=1)
    assert gap[np.flatnonzero(~before)[0]] > 1e-4  # measured 3.6e-3 at 0.32
    assert gap[~before].max() > 1e-2


def test_unknown_parameter_name_raises_before_the_simulation(rollout):
    # t' after T: only configure (before the Simulator starts) can see the bad name.
    late = PlantParameterChange(time=5.0, values={"cart_weight": 0.5, "cart_mass": 0.3})
    with pytest.raises(ValueError, match=r"\['cart_weight'\].*cartpole task"):
        rollout.run(START, 0.2, disturbance=late)
    early = PlantParameterChange(time=0.1, values={"cart_weight": 0.5})
    with pytest.raises(ValueError, match=r"\['cart_weight'\].*cartpole task"):
        rollout.run(START, 0.2, disturbance=early)


def test_a_mixture_draws_its_members_by_weight_from_the_rollout_generator():
    from diagrams.disturbances import DisturbanceMixture, ParameterChangeFamily

    light = ParameterChangeFamily((("cart_mass", 0.1),), True)
    heavy = ParameterChangeFamily((("pole_mass", 0.3),), True)
    mixture = DisturbanceMixture(((3.0, light), (1.0, heavy), (1.0, None)))
    np.testing.assert_allclose(mixture.probabilities(), [0.6, 0.2, 0.2])
    draws = [mixture.draw(0.5, np.random.default_rng([7, k])) for k in range(2000)]
    kinds = ["none" if isinstance(d, NoDisturbance) else next(iter(d.values)) for d in draws]
    shares = {kind: kinds.count(kind) / len(kinds) for kind in ("cart_mass", "pole_mass", "none")}
    assert shares["cart_mass"] == pytest.approx(0.6, abs=0.04)
    assert shares["pole_mass"] == pytest.approx(0.2, abs=0.03)
    assert all(d.time == 0.5 for d in draws)
    again = mixture.draw(0.5, np.random.default_rng([7, 3]))
    assert type(again) is type(draws[3]) and getattr(again, "values", None) == getattr(
        draws[3], "values", None
    )  # the rollout's own generator decides


@pytest.mark.parametrize("members", [(), ((0.0, None),), ((float("nan"), None),)])
def test_a_mixture_rejects_empty_or_non_positive_weights(members):
    from diagrams.disturbances import DisturbanceMixture

    with pytest.raises(ValueError, match="DisturbanceMixture.members"):
        DisturbanceMixture(members)


def test_an_identifying_expert_in_the_hybrid_loop_learns_from_the_switchs_control():
    """The learner drives throughout (threshold inf) while the expert idles; the change is told
    to nobody, yet the expert's identifier, fed the switch's control (the learner's forces),
    has the new cart mass when control would come back. Fed the idle expert's held output
    instead, it would learn nothing true."""
    torch.manual_seed(0)
    network = BayesianMLP(5, 1, hidden_sizes=(16, 16)).eval()
    rollout = MakeHybridRollout(
        CartPoleTask(), network, PolicyConfig(num_samples=4), expert_model=IdentifiedModel()
    )
    loop = rollout.loop
    simulator = loop.create_simulator(START, initialize=False)
    context = simulator.get_mutable_context()
    switch_context = loop.switch.GetMyMutableContextFromRoot(context)
    loop.switch.set_threshold(switch_context, math.inf)
    change = PlantParameterChange(0.5, {"cart_mass": 0.3}, expert_knows=False)
    change.configure(loop, context)
    simulator.Initialize()
    simulator.AdvanceTo(change.time)
    change.apply(loop, context)
    simulator.AdvanceTo(1.5)
    assert np.all(loop.logs(context)["mode"] == LEARNER)
    assert loop.expert.estimate(context)[0] == pytest.approx(0.3, rel=1e-3)
