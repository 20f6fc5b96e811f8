"""The rally car's dynamic bicycle: scalar conversion, parameters in the context, behaviour."""

import numpy as np
import pytest
from pydrake.autodiffutils import ExtractGradient, InitializeAutoDiff
from pydrake.symbolic import Variable
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from systems.plants.bicycle import (
    PARAMETER_NAMES,
    BicycleParams,
    BicyclePlant,
    bicycle_dynamics,
    kinematic_turn_radius,
)

CRUISE_THROTTLE = 0.113  # rolling resistance and drag at 5 m/s over the 60 N drive force


def _drive(control, seconds=20.0, **parameters):
    builder = DiagramBuilder()
    plant = builder.AddSystem(BicyclePlant())
    source = builder.AddSystem(ConstantVectorSource(control))
    builder.Connect(source.get_output_port(), plant.get_control_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = plant.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    if parameters:
        plant.set_parameters(context, **parameters)
    context.SetContinuousState([0, 0, 0, 5.0, 0, 0])
    simulator.AdvanceTo(seconds)
    return plant.get_state_output_port().Eval(context)


def test_scalar_conversions_and_ports():
    plant = BicyclePlant()
    assert plant.get_control_input_port().size() == 2
    assert plant.get_state_output_port().size() == 6
    assert plant.ToAutoDiffXd().num_continuous_states() == 6
    assert plant.ToSymbolic().num_continuous_states() == 6


def test_straight_line_cruise_holds_about_five_metres_per_second():
    state = _drive([0.0, CRUISE_THROTTLE])
    assert state[3] == pytest.approx(5.0, abs=0.05)
    assert abs(state[1]) < 1e-9 and abs(state[5]) < 1e-9


def test_steering_turns_left_and_understeers():
    state = _drive([0.2, CRUISE_THROTTLE])
    speed = np.hypot(state[3], state[4])
    radius = speed / state[5]
    assert state[5] > 0  # positive steering turns left (counter-clockwise)
    assert kinematic_turn_radius(BicycleParams(), 0.2) < radius < 11.0


def test_lower_friction_in_the_context_turns_wider():
    dry = _drive([0.6, 0.3], seconds=5.0)
    wet = _drive([0.6, 0.3], seconds=5.0, friction=0.3)
    assert wet[5] < dry[5]


def test_inputs_saturate_at_one():
    np.testing.assert_allclose(_drive([3.0, 5.0], seconds=2.0), _drive([1.0, 1.0], seconds=2.0))


def test_autodiff_jacobians_match_central_differences():
    rng = np.random.default_rng(0)
    parameters = BicycleParams().as_vector()
    for _ in range(5):
        point = np.concatenate(
            [rng.normal(0, 3, 3), [rng.uniform(2, 7)], rng.normal(0, 0.5, 2), rng.uniform(-1, 1, 2)]
        )
        values = InitializeAutoDiff(point)[:, 0]
        result = bicycle_dynamics(values[:6], values[6:], parameters)
        jacobian = ExtractGradient(np.array(list(result)))
        step = 1e-6
        numeric = np.column_stack(
            [
                (
                    bicycle_dynamics((point + step * e)[:6], (point + step * e)[6:], parameters)
                    - bicycle_dynamics((point - step * e)[:6], (point - step * e)[6:], parameters)
                )
                / (2 * step)
                for e in np.eye(8)
            ]
        )
        np.testing.assert_allclose(jacobian, numeric, atol=1e-6)


# numpy's object-dtype ufunc loops report floating-point flags that Drake's symbolic code
# leaves raised (no value here is invalid: the expressions evaluate to the float dynamics)
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_symbolic_dynamics_evaluate_to_the_float_ones():
    symbols = [Variable(name) for name in ("vx", "vy", "r")]
    state = np.array([0.0, 0.0, 0.1, *symbols], dtype=object)
    result = bicycle_dynamics(state, np.array([0.3, 0.2]), BicycleParams().as_vector())
    env = dict(zip(symbols, [4.0, 0.1, 0.3], strict=True))
    floats = bicycle_dynamics(
        np.array([0, 0, 0.1, 4.0, 0.1, 0.3]), np.array([0.3, 0.2]), BicycleParams().as_vector()
    )
    np.testing.assert_allclose([e.Evaluate(env) for e in result[3:]], floats[3:], rtol=1e-12)


def test_bad_parameters_name_the_field():
    with pytest.raises(ValueError, match="friction"):
        BicycleParams(friction=-0.1).validate()
    with pytest.raises(ValueError, match="unknown"):
        BicyclePlant().set_parameters(BicyclePlant().CreateDefaultContext(), grip=1.0)
    assert len(BicycleParams().as_vector()) == len(PARAMETER_NAMES)


def test_compiled_dynamics_equal_the_generic_formula():
    from systems.plants.bicycle import BicycleModel

    rng = np.random.default_rng(7)
    model = BicycleModel()
    for _ in range(20):
        state = np.concatenate([rng.normal(0, 3, 3), [rng.uniform(0, 7)], rng.normal(0, 0.5, 2)])
        control = rng.uniform(-1, 1, 2)
        np.testing.assert_allclose(
            model.float_dynamics(list(state), list(control), list(model.default_parameters())),
            bicycle_dynamics(state, control, model.default_parameters()),
            rtol=1e-12,
            atol=1e-12,
        )
