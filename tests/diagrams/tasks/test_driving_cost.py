"""The driving cost: its residual Jacobian equals finite differences, its pieces pull the
right way, and the DDP expert on the true model follows the oval."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from diagrams.tasks.driving_cost import TrackCost, TrackCostConfig
from systems.control.mpc import DdpMpcController, MpcConfig
from systems.plants.bicycle import BicycleModel, BicyclePlant
from systems.world.track import OvalTrack

TRACK = OvalTrack()


def _states(count, seed):
    rng = np.random.default_rng(seed)
    x, y, heading = TRACK.centreline(
        rng.uniform(0, TRACK.length, count), rng.uniform(-1.5, 1.5, count)
    )
    return np.column_stack(
        [
            x,
            y,
            heading + rng.normal(0, 0.5, count),
            rng.uniform(3, 7, count),
            rng.normal(0, 0.3, count),
            rng.normal(0, 1, count),
        ]
    )


def test_residual_jacobian_equals_central_differences():
    cost = TrackCost(TRACK, obstacles=[[0.0, -6.155], [8.0, 3.0]])
    states = _states(30, 0)
    _, jacobian = cost.state_residuals(states)
    step = 1e-6
    for i in range(6):
        shift = np.zeros(6)
        shift[i] = step
        plus, _ = cost.state_residuals(states + shift)
        minus, _ = cost.state_residuals(states - shift)
        np.testing.assert_allclose(jacobian[..., i], (plus - minus) / (2 * step), atol=1e-6)


def test_gradient_is_the_residuals_through_their_jacobian():
    cost = TrackCost(TRACK)
    states, controls = _states(10, 1), np.random.default_rng(2).uniform(-1, 1, (10, 2))
    lx, lu, _, _ = cost.running_derivatives(states, controls)
    step = 1e-6
    for i in range(6):
        shift = np.zeros(6)
        shift[i] = step
        numeric = (
            cost.running(states + shift, controls) - cost.running(states - shift, controls)
        ) / (2 * step)
        np.testing.assert_allclose(lx[:, i], numeric, atol=1e-6)
    shift = np.array([step, 0.0])
    numeric = (cost.running(states, controls + shift) - cost.running(states, controls - shift)) / (
        2 * step
    )
    np.testing.assert_allclose(lu[:, 0], numeric, atol=1e-6)


def test_the_cost_is_lowest_on_the_centreline_at_speed_and_higher_near_an_obstacle():
    cost = TrackCost(TRACK, obstacles=[[0.0, -6.155]])
    on_line = np.array([5.0, -6.155, 0.0, 5.0, 0.0, 0.0])
    for index, value in ((1, -5.5), (2, 0.4), (3, 4.0)):
        off = on_line.copy()
        off[index] = value
        assert cost.running(off, np.array([0.0, 0.11])) > cost.running(
            on_line, np.array([0.0, 0.11])
        )
    near = on_line.copy()
    near[0] = 0.3
    assert (
        cost.running(near, np.array([0.0, 0.11]))
        > cost.running(on_line, np.array([0.0, 0.11])) + 50
    )


def test_bad_weights_are_named():
    with pytest.raises(ValueError, match="lateral"):
        TrackCost(TRACK, TrackCostConfig(lateral=-1.0))
    with pytest.raises(ValueError, match="obstacles"):
        TrackCost(TRACK, obstacles=[[np.nan, 0.0]])


def test_ddp_on_the_true_model_follows_the_oval():
    config = MpcConfig(
        period=0.02,
        horizon=75,
        force_limit=1.0,
        state_weights=[0.0] * 6,
        terminal_weights=[0.0] * 6,
        state_limits=None,
        initial_guess_amplitude=0.0,
        max_iterations_per_tick=3,
        cold_start_iterations=20,
    )
    builder = DiagramBuilder()
    plant = builder.AddSystem(BicyclePlant())
    expert = builder.AddSystem(DdpMpcController(BicycleModel(), config, cost=TrackCost(TRACK)))
    builder.Connect(plant.get_state_output_port(), expert.get_input_port(0))
    builder.Connect(expert.get_output_port(0), plant.get_control_input_port())
    simulator = Simulator(builder.Build())
    root = simulator.get_mutable_context()
    plant_context = plant.GetMyMutableContextFromRoot(root)
    plant_context.SetContinuousState([0.0, -6.155 + 0.5, 0.2, 5.0, 0.0, 0.0])
    expert.get_input_port(1).FixValue(expert.GetMyMutableContextFromRoot(root), [1.0])
    worst = 0.0
    for k in range(1, 27):  # 13 s: more than a lap at 5 m/s
        simulator.AdvanceTo(0.5 * k)
        state = plant.get_state_output_port().Eval(plant_context)
        worst = max(worst, abs(float(TRACK.lateral(state[0], state[1]))))
    assert worst < 0.6  # from 0.5 m off with a 0.2 rad heading error, well inside 1.675 m
    assert abs(state[3] - 5.0) < 0.3
