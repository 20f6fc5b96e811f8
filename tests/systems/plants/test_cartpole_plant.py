"""The plant is Gym's cart-pole, converts to AutoDiffXd / symbolic, and has context parameters."""

import math

import numpy as np
import pytest
from pydrake.autodiffutils import AutoDiffXd
from pydrake.geometry import SceneGraph
from pydrake.symbolic import Expression, Variable
from pydrake.systems.framework import DiagramBuilder

from systems.plants.cartpole import CartPoleGeometry, CartPoleParams, CartPolePlant


def gym_step(state, force, tau=0.02):
    """Gym's CartPoleEnv.step, transcribed from gym/envs/classic_control/cartpole.py."""
    gravity, masscart, masspole, length = 9.8, 1.0, 0.1, 0.5
    total_mass = masspole + masscart
    polemass_length = masspole * length
    x, x_dot, theta, theta_dot = state
    costheta, sintheta = math.cos(theta), math.sin(theta)
    temp = (force + polemass_length * theta_dot**2 * sintheta) / total_mass
    thetaacc = (gravity * sintheta - costheta * temp) / (
        length * (4.0 / 3.0 - masspole * costheta**2 / total_mass)
    )
    xacc = temp - polemass_length * thetaacc * costheta / total_mass
    return np.array(
        [x + tau * x_dot, x_dot + tau * xacc, theta + tau * theta_dot, theta_dot + tau * thetaacc]
    )


def test_euler_step_of_plant_derivatives_equals_gym_step():
    plant = CartPolePlant()
    context = plant.CreateDefaultContext()
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(1000):
        state = rng.uniform([-2.4, -3, -np.pi, -6], [2.4, 3, np.pi, 6])
        force = rng.uniform(-10, 10)
        context.SetContinuousState(state)
        plant.get_control_input_port().FixValue(context, [force])
        derivative = plant.EvalTimeDerivatives(context).CopyToVector()
        worst = max(worst, np.max(np.abs(state + 0.02 * derivative - gym_step(state, force))))
    assert worst < 1e-9


def test_force_saturates_at_the_limit():
    plant = CartPolePlant(CartPoleParams(force_limit=10.0))
    context = plant.CreateDefaultContext()
    context.SetContinuousState([0, 0, 0.3, 0])
    plant.get_control_input_port().FixValue(context, [10.0])
    at_limit = plant.EvalTimeDerivatives(context).CopyToVector()
    plant.get_control_input_port().FixValue(context, [50.0])
    beyond = plant.EvalTimeDerivatives(context).CopyToVector()
    np.testing.assert_array_equal(at_limit, beyond)


def float_derivatives(plant, context, state, force):
    """The float plant's time derivatives at ``state`` under ``force`` (in ``context``)."""
    context.SetContinuousState(state)
    plant.get_control_input_port().FixValue(context, [force])
    return plant.EvalTimeDerivatives(context).CopyToVector()


def test_scalar_conversion_keeps_parameters_and_gives_gradients():
    plant = CartPolePlant()
    context = plant.CreateDefaultContext()
    plant.set_cart_mass(context, 0.3)
    state, force = np.array([0.1, -0.4, 0.2, 0.7]), 1.0
    ad_plant = plant.ToAutoDiffXd()
    ad_context = ad_plant.CreateDefaultContext()
    ad_context.SetTimeStateAndParametersFrom(context)
    # d/d theta of the derivatives: the autodiff gradient against a central difference.
    ad_state = [AutoDiffXd(value, [1.0 if i == 2 else 0.0]) for i, value in enumerate(state)]
    ad_context.SetContinuousState(ad_state)
    ad_plant.get_control_input_port().FixValue(ad_context, [AutoDiffXd(force, [0.0])])
    ad_derivatives = ad_plant.EvalTimeDerivatives(ad_context).CopyToVector()
    assert ad_plant.get_parameters(ad_context)[0].value() == pytest.approx(0.3)
    values = np.array([d.value() for d in ad_derivatives])
    gradient = np.array([d.derivatives()[0] for d in ad_derivatives])
    np.testing.assert_allclose(values, float_derivatives(plant, context, state, force), atol=1e-14)
    h = 1e-6
    step = np.array([0.0, 0.0, h, 0.0])
    central = (
        float_derivatives(plant, context, state + step, force)
        - float_derivatives(plant, context, state - step, force)
    ) / (2 * h)
    np.testing.assert_allclose(gradient, central, rtol=1e-7, atol=1e-8)
    assert abs(gradient[1]) > 0.1 and abs(gradient[3]) > 1.0  # the angle matters to both


# numpy's object-dtype sin and cos on a symbolic Expression report "invalid value" under pytest
# (a floating-point status flag, not a value: the expressions are checked numerically below).
@pytest.mark.filterwarnings("ignore:invalid value encountered in (sin|cos):RuntimeWarning")
def test_symbolic_conversion_evaluates_to_the_float_derivatives():
    plant = CartPolePlant()
    context = plant.CreateDefaultContext()
    plant.set_cart_mass(context, 0.3)
    symbolic_plant = plant.ToSymbolic()
    symbolic_context = symbolic_plant.CreateDefaultContext()
    symbolic_context.SetTimeStateAndParametersFrom(context)
    variables = [Variable(name) for name in ("x", "xdot", "theta", "thetadot")]
    force = Variable("force")
    symbolic_context.SetContinuousState([Expression(v) for v in variables])
    symbolic_plant.get_control_input_port().FixValue(symbolic_context, [Expression(force)])
    expressions = symbolic_plant.EvalTimeDerivatives(symbolic_context).CopyToVector()
    rng = np.random.default_rng(1)
    # Forces inside and beyond the 10 N limit: the saturation is part of the expression.
    for value in (3.0, -25.0, 40.0):
        state = rng.uniform([-2.0, -2.0, -np.pi, -5.0], [2.0, 2.0, np.pi, 5.0])
        environment = dict(zip(variables, state, strict=True)) | {force: value}
        evaluated = [expression.Evaluate(environment) for expression in expressions]
        expected = float_derivatives(plant, context, state, value)
        np.testing.assert_allclose(evaluated, expected, rtol=1e-12, atol=1e-12)


def test_cart_mass_is_a_context_parameter_that_changes_the_dynamics():
    plant = CartPolePlant()
    context = plant.CreateDefaultContext()
    context.SetContinuousState([0, 0, 0.1, 0])
    plant.get_control_input_port().FixValue(context, [5.0])
    nominal = plant.EvalTimeDerivatives(context).CopyToVector()[1]
    plant.set_cart_mass(context, 0.1)
    light = plant.EvalTimeDerivatives(context).CopyToVector()[1]
    assert light > 3 * nominal  # a lighter cart accelerates far more under the same force
    np.testing.assert_allclose(plant.get_parameters(context), [0.1, 0.1, 0.5, 9.8])


@pytest.mark.parametrize(
    "field, value",
    [("cart_mass", -1.0), ("pole_mass", 0.0), ("pole_half_length", float("nan"))],
)
def test_bad_parameters_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        CartPolePlant(CartPoleParams(**{field: value}))
    plant = CartPolePlant()
    with pytest.raises(ValueError, match=field):
        plant.set_parameters(plant.CreateDefaultContext(), **{field: value})


def test_unknown_parameter_name_raises():
    plant = CartPolePlant()
    with pytest.raises(ValueError, match="unknown cart-pole parameter"):
        plant.set_parameters(plant.CreateDefaultContext(), cart_weight=1.0)


def test_geometry_registers_three_parts_and_poses_the_pole_with_theta():
    builder = DiagramBuilder()
    scene_graph = builder.AddSystem(SceneGraph())
    plant = builder.AddSystem(CartPolePlant())
    geometry = CartPoleGeometry.AddToBuilder(builder, plant.get_state_output_port(), scene_graph)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant.GetMyMutableContextFromRoot(context).SetContinuousState([0.5, 0, math.pi / 2, 0])
    plant.get_control_input_port().FixValue(plant.GetMyMutableContextFromRoot(context), [0.0])
    inspector = scene_graph.model_inspector()
    assert inspector.num_geometries() == 3
    poses = geometry.get_geometry_pose_output_port().Eval(geometry.GetMyContextFromRoot(context))
    pole_pose = poses.value(geometry._pole_frame)
    # theta = +90 deg tips the pole towards +x: its axis (local z) points along world +x.
    np.testing.assert_allclose(pole_pose.rotation().matrix()[:, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(pole_pose.translation()[0], 0.5)
