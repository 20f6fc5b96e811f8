"""Online identification of the cart-pole (``OnlineParameterIdentifier``, ``CartPoleRegressor``).

The identifier is ticked by hand on a fixed-input context, with states from Gym's explicit
Euler step (what the default plant integrates), so every row is known exactly; one test runs
it in a Drake Diagram beside the plant and a zero-order hold.
"""

import math

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import Sine, ZeroOrderHold

from diagrams.tasks.cartpole import CartPoleTask, gym_simulator_config
from systems.learning.identification import IdentificationConfig
from systems.plants.cartpole import PARAMETER_NAMES, CartPoleParams, cartpole_dynamics
from systems.plants.cartpole_regressor import CartPoleRegressor

PERIOD = 0.02
NOMINAL = CartPoleParams().as_vector()


class Harness:
    """An identifier on its own context, fed one measured state and applied control a tick."""

    def __init__(self, config: IdentificationConfig | None = None) -> None:
        self.system = CartPoleTask().make_identifier(config, PERIOD)
        self.context = self.system.CreateDefaultContext()

    def tick(self, state, control) -> None:
        """One periodic update at the current inputs (the control applied since the last)."""
        self.system.get_state_input_port().FixValue(self.context, np.asarray(state, float))
        self.system.get_control_input_port().FixValue(self.context, np.asarray(control, float))
        self.context.SetDiscreteState(self.system.EvalUniquePeriodicDiscreteUpdate(self.context))

    @property
    def estimate(self) -> np.ndarray:
        return self.system.estimate(self.context)

    @property
    def status(self) -> dict:
        return self.system.status(self.context)


def euler_drive(parameters, ticks: int, seed: int = 0, start=None, limit: float = 10.0):
    """``(states (ticks + 1, 4), controls (ticks,))`` of Gym's Euler step under random forces."""
    rng = np.random.default_rng(seed)
    state = np.array([0.0, 0.0, 0.3, 0.0]) if start is None else np.asarray(start, float)
    states, controls = [state], rng.uniform(-limit, limit, ticks)
    for force in controls:
        state = state + PERIOD * cartpole_dynamics(state, float(force), parameters)
        states.append(state)
    return np.array(states), controls


def feed(harness: Harness, states, controls) -> None:
    """Tick ``k`` sees ``states[k]`` and the control applied over the tick before it."""
    harness.tick(states[0], [0.0])
    for state, control in zip(states[1:], controls, strict=True):
        harness.tick(state, [control])


def changed(**values) -> np.ndarray:
    return np.array([values.get(name, NOMINAL[i]) for i, name in enumerate(PARAMETER_NAMES)])


def test_regressor_rows_hold_exactly_and_base_parameters_round_trip():
    regressor = CartPoleRegressor()
    truth = changed(cart_mass=0.3, pole_mass=0.2, pole_half_length=0.7, gravity=11.0)
    np.testing.assert_allclose(
        regressor.physical_parameters(regressor.base_parameters(truth)), truth
    )
    rng = np.random.default_rng(1)
    for _ in range(5):
        state, force = rng.normal(size=4), rng.uniform(-10, 10)
        rows, targets = regressor.regressor(state, cartpole_dynamics(state, force, truth), [force])
        np.testing.assert_allclose(rows @ regressor.base_parameters(truth), targets, atol=1e-12)


@pytest.mark.parametrize(
    "values",
    [{"cart_mass": 0.1}, {"pole_mass": 0.3}, {"pole_half_length": 0.3}, {"gravity": 12.25}],
    ids=lambda values: next(iter(values)),
)
def test_every_parameter_is_identified_after_an_unannounced_change(values):
    """Nominal ticks, then the plant changes: a forget, and every parameter within 0.1%."""
    harness = Harness()
    states, controls = euler_drive(NOMINAL, 40, seed=2)
    feed(harness, states, controls)
    np.testing.assert_allclose(harness.estimate, NOMINAL, rtol=1e-6)
    after, forces = euler_drive(changed(**values), 20, seed=3, start=states[-1])
    for state, force in zip(after[1:], forces, strict=True):
        harness.tick(state, [force])
    assert harness.status["resets"] == 1
    np.testing.assert_allclose(harness.estimate, changed(**values), rtol=1e-3)


def test_without_forgetting_the_old_plant_keeps_its_weight():
    """The same change with the surprise test off: the estimate stays between the plants."""
    harness = Harness(IdentificationConfig(surprise_threshold=1e300))
    states, controls = euler_drive(NOMINAL, 200, seed=2)
    feed(harness, states, controls)
    after, forces = euler_drive(changed(cart_mass=0.1), 20, seed=3, start=states[-1])
    for state, force in zip(after[1:], forces, strict=True):
        harness.tick(state, [force])
    assert harness.status["resets"] == 0
    assert abs(harness.estimate[0] - 0.1) > 0.05  # 20 new ticks against 200 old ones


def test_the_control_paired_with_a_difference_is_the_one_applied_over_it():
    """In a Diagram, a zero-order hold (a discrete state, as every controller here) drives the
    plant: the identifier pairs x_(k-1), x_k with the hold's value over [t_(k-1), t_k).
    Pairing with the hold's next value would leave the estimate far off."""
    task = CartPoleTask(CartPoleParams(cart_mass=0.4, pole_mass=0.2))
    builder = DiagramBuilder()
    plant = builder.AddSystem(task.make_plant())
    source = builder.AddSystem(Sine(np.array([8.0]), np.array([9.0]), np.array([0.3])))
    hold = builder.AddSystem(ZeroOrderHold(PERIOD, 1))
    identifier = builder.AddSystem(CartPoleTask().make_identifier(None, PERIOD))
    builder.Connect(source.get_output_port(0), hold.get_input_port())
    builder.Connect(hold.get_output_port(), plant.get_control_input_port())
    builder.Connect(plant.get_state_output_port(), identifier.get_state_input_port())
    builder.Connect(hold.get_output_port(), identifier.get_control_input_port())
    simulator = Simulator(builder.Build())
    from pydrake.systems.analysis import ApplySimulatorConfig

    ApplySimulatorConfig(gym_simulator_config(), simulator)
    context = simulator.get_mutable_context()
    plant.GetMyMutableContextFromRoot(context).SetContinuousState([0.0, 0.0, 0.2, 0.0])
    simulator.AdvanceTo(1.0)
    estimate = identifier.estimate(identifier.GetMyContextFromRoot(context))
    np.testing.assert_allclose(estimate, task.params.as_vector(), rtol=1e-3)


def test_the_applied_control_is_saturated_as_the_plant_saturates_it():
    """Commands beyond the actuator's 10 N (the plant applies 10 N) still identify exactly."""
    harness = Harness()
    states, controls = euler_drive(changed(cart_mass=0.5), 30, seed=4)
    saturated = np.clip(controls, -10, 10)
    assert np.array_equal(saturated, controls)  # the drive's forces are within the limit
    commanded = np.where(np.abs(controls) > 5, 3.0 * controls, controls)  # some far beyond it
    states, _ = euler_drive(changed(cart_mass=0.5), 30, seed=4)
    recomputed = [states[0]]
    for force in np.clip(commanded, -10, 10):
        recomputed.append(
            recomputed[-1]
            + PERIOD * cartpole_dynamics(recomputed[-1], force, changed(cart_mass=0.5))
        )
    feed(harness, np.array(recomputed), commanded)
    np.testing.assert_allclose(harness.estimate, changed(cart_mass=0.5), rtol=1e-3)


@pytest.mark.parametrize("bad", [math.nan, math.inf, 5e3], ids=["nan", "inf", "saturated"])
def test_a_bad_measurement_never_reaches_the_estimate(bad):
    harness = Harness()
    states, controls = euler_drive(changed(cart_mass=0.5), 30, seed=5)
    feed(harness, states[:20], controls[:19])
    before = harness.estimate
    corrupt = states[20].copy()
    corrupt[2] = bad
    harness.tick(corrupt, [controls[19]])
    assert harness.status["held"] == 1.0
    np.testing.assert_array_equal(harness.estimate, before)
    for state, control in zip(states[21:], controls[20:], strict=True):  # recovers after it
        harness.tick(state, [control])
    assert harness.status["held"] == 0.0
    assert np.all(np.isfinite(harness.estimate))
    np.testing.assert_allclose(harness.estimate, changed(cart_mass=0.5), rtol=1e-3)


def test_a_non_finite_control_is_skipped_too():
    harness = Harness()
    states, controls = euler_drive(NOMINAL, 10, seed=6)
    feed(harness, states[:5], controls[:4])
    before = harness.estimate
    harness.tick(states[5], [math.nan])
    assert harness.status["held"] == 1.0
    np.testing.assert_array_equal(harness.estimate, before)


def test_an_estimate_outside_physics_is_clipped_and_flagged():
    """Data no physical cart-pole makes (a negative cart mass) leave a clipped estimate."""
    harness = Harness()
    states, controls = euler_drive(changed(cart_mass=-0.05), 6, seed=7)
    feed(harness, states, controls)
    assert harness.status["clipped"] == 1.0
    low = 0.02 * NOMINAL[0]
    assert harness.estimate[0] == pytest.approx(low)
    covariance = harness.system.GetOutputPort("parameter_covariance").Eval(harness.context)
    assert covariance.shape == (16,)


def test_the_covariance_shrinks_as_ticks_come_and_grows_back_at_a_forget():
    harness = Harness()
    port = harness.system.get_parameter_covariance_output_port()
    prior = np.diag(port.Eval(harness.context).reshape(4, 4)).copy()
    states, controls = euler_drive(NOMINAL, 30, seed=8)
    feed(harness, states, controls)
    learned = np.diag(port.Eval(harness.context).reshape(4, 4))
    assert np.all(learned < 1e-3 * prior)
    after, forces = euler_drive(changed(gravity=7.35), 1, seed=9, start=states[-1])
    harness.tick(after[1], [forces[0]])
    np.testing.assert_allclose(np.diag(port.Eval(harness.context).reshape(4, 4)), prior, rtol=1e-6)


@pytest.mark.parametrize(
    "field, value",
    [
        ("noise_std", 0.0),
        ("forgetting_factor", 1.5),
        ("reset_holdoff", -1),
        ("parameter_range", [2.0, 3.0]),
        ("measurement_limit", math.nan),
    ],
)
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        IdentificationConfig(**{field: value}).validate()
