"""The plant is Gym's cart-pole, converts to AutoDiffXd / symbolic, and has context parameters."""

import math

import numpy as np
import pytest
from pydrake.autodiffutils import AutoDiffXd
from pydrake.geometry import SceneGraph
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


def test_scalar_conversion_keeps_parameters_and_gives_gradients():
    plant = CartPolePlant()
    context = plant.CreateDefaultContext()
    plant.set_cart_mass(context, 0.3)
    ad_plant = plant.ToAutoDiffXd()
    ad_context = ad_plant.CreateDefaultContext()
    ad_context.SetTimeStateAndParametersFrom(context)
    ad_context.SetContinuousState([AutoDiffXd(0.0), AutoDiffXd(0.0), AutoDiffXd(0.2, [1.0]), 0.0])
    ad_plant.get_control_input_port().FixValue(ad_context, [AutoDiffXd(1.0)])
    xddot = ad_plant.EvalTimeDerivatives(ad_context).CopyToVector()[1]
    assert ad_plant.get_parameters(ad_context)[0].value() == pytest.approx(0.3)
    assert xddot.derivatives().shape == (1,)
    assert plant.ToSymbolic() is not None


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
