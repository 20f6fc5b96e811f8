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


@pytest.mark.parametrize("previous", [None, [0.4, 0.1]])
def test_control_derivatives_are_those_of_the_total_with_the_steering_rate(previous):
    """The steering rate couples knots: ``dt * l_u`` is the total's exact gradient in each
    knot's controls and ``dt * l_uu`` its Hessian's diagonal (the total is quadratic in them)."""
    cost = TrackCost(TRACK, TrackCostConfig(steering_rate=0.05), time_step=0.02)
    if previous is not None:
        cost.set_previous_control(previous)
    states, controls = _states(11, 1), np.random.default_rng(2).uniform(-1, 1, (10, 2))
    _, lu, _, luu = cost.running_derivatives(states[:-1], controls)
    step = 1e-4
    for t in range(10):
        for i in range(2):
            shift = np.zeros((10, 2))
            shift[t, i] = step
            plus = cost.total(states, controls + shift, 0.02)
            minus = cost.total(states, controls - shift, 0.02)
            middle = cost.total(states, controls, 0.02)
            np.testing.assert_allclose(0.02 * lu[t, i], (plus - minus) / (2 * step), atol=1e-6)
            curvature = (plus - 2 * middle + minus) / step**2
            np.testing.assert_allclose(0.02 * luu[t, i, i], curvature, rtol=1e-4)


def test_the_steering_rate_prices_the_change_from_the_last_applied_control():
    cost = TrackCost(TRACK, TrackCostConfig(steering_rate=0.05), time_step=0.02)
    steady = np.tile([0.3, 0.11], (5, 1))
    assert cost.rate_cost(steady) == 0.0
    cost.set_previous_control([0.0, 0.11])
    # one step of 0.3 in 0.02 s: 0.02 * 0.05 / 2 * (0.3 / 0.02)^2
    assert cost.rate_cost(steady) == pytest.approx(0.1125)
    with pytest.raises(ValueError, match="time_step"):
        cost.total(np.zeros((6, 6)), steady, 0.05)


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
    with pytest.raises(ValueError, match="steering_rate"):
        TrackCost(TRACK, TrackCostConfig(steering_rate=-0.1))
    with pytest.raises(ValueError, match="time_step"):
        TrackCost(TRACK, time_step=0.0)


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


def _approach(cost_config, seconds=4.0, offset=0.2):
    """The true-model expert from 10 m before an obstacle parked on the top straight's
    centreline: ``(states, controls, expert)``."""
    from diagrams.expert_rollout import ExpertRollout
    from diagrams.tasks.driving import DrivingTask

    task = DrivingTask()
    track = task.track
    obstacle_x, obstacle_y, _ = track.centreline(track.length / 2)
    obstacle = [[float(obstacle_x), float(obstacle_y)]]
    expert = task.make_expert(None, obstacle, cost_config)
    rollout = ExpertRollout(task, expert, 0.02, task.simulator_config())
    x, y, heading = track.centreline(track.length / 2 - 10.0, offset)
    episode = rollout.run(np.array([float(x), float(y), float(heading), 5.0, 0.0, 0.0]), seconds)
    states = episode.logs["state"]
    return states, episode.logs["control"], task.closest_approach(states, obstacle), task


def test_the_expert_goes_round_a_parked_obstacle_at_speed():
    states, _, closest, task = _approach(TrackCostConfig())
    assert closest > 0.65  # half the car and the cone
    assert task.laps(states) > 0.25  # 15 m on: 5 m past it (a lap is 61.7 m)
    lateral = np.abs(task.track.lateral(states[:, 0], states[:, 1]))
    assert np.max(lateral) < task.track.half_width - 0.3


def test_the_steering_rate_cost_smooths_the_steering():
    _, smooth, _, _ = _approach(TrackCostConfig(), seconds=3.0)
    _, rough, _, _ = _approach(TrackCostConfig(steering_rate=0.0), seconds=3.0)
    rate = [np.sqrt(np.mean((np.diff(c[:, 0]) / 0.02) ** 2)) for c in (smooth, rough)]
    assert rate[0] < 0.5 * rate[1]


def test_the_expert_hands_its_last_control_to_the_cost():
    from diagrams.tasks.driving import DrivingTask

    task = DrivingTask()
    expert = task.make_expert()
    context = expert.CreateDefaultContext()
    expert.get_input_port(0).FixValue(context, [0.0, -6.155, 0.0, 5.0, 0.0, 0.0])
    expert.get_input_port(1).FixValue(context, [1.0])
    context.get_mutable_discrete_state(0).SetFromVector([0.7, -0.2])
    Simulator(expert, context).AdvanceTo(0.01)  # the tick at t = 0
    np.testing.assert_array_equal(expert.solver.cost.previous_control, [0.7, -0.2])
