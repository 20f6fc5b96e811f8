"""The driving cost prices every obstacle it is given, not only the first."""

import math

import numpy as np
import pytest

from diagrams.tasks.driving_cost import TrackCost, TrackCostConfig
from systems.world.track import OvalTrack

TRACK = OvalTrack()
CRUISE = np.array([0.0, 0.11])


def _on_the_line(distance: float, ahead: float) -> np.ndarray:
    """A state on the centreline ``ahead`` m past arc length ``distance``, heading along it at
    the target speed: the state terms are (nearly) zero, the obstacles' bumps remain."""
    x, y, heading = TRACK.centreline(distance + ahead)
    return np.array([float(x), float(y), float(heading), 5.0, 0.0, 0.0])


def test_each_of_several_obstacles_raises_the_cost_where_it_stands():
    """Three obstacles far apart (the two straights and an arc's apex): next to each (0.3 m
    ahead of its centre along the line, at distance ``d`` from it) the cost exceeds the
    obstacle-free cost by exactly that obstacle's bump ``w/2 exp(-d^2 / (2 sigma^2))``, in
    the running and the terminal cost; the others are metres away and add nothing
    measurable."""
    config = TrackCostConfig()
    places = [0.0, TRACK.length / 4, TRACK.length / 2]  # (0, -6.155), (11.915, 0), (0, 6.155)
    obstacles = [_on_the_line(s, 0.0)[:2].tolist() for s in places]
    priced = TrackCost(TRACK, config, obstacles=obstacles)
    free = TrackCost(TRACK, config)
    for place, obstacle in zip(places, obstacles, strict=True):
        state = _on_the_line(place, 0.3)
        d = math.dist(state[:2], obstacle)  # 0.3 on the straights, the chord on the arc
        bump = 0.5 * config.obstacle * math.exp(-(d**2) / (2 * config.obstacle_radius**2))
        extra = priced.running(state, CRUISE) - free.running(state, CRUISE)
        assert extra == pytest.approx(bump, rel=1e-9), place
        terminal = priced.terminal(state) - free.terminal(state)
        assert terminal == pytest.approx(config.terminal_scale * bump, rel=1e-9), place
    # Far from all of them the obstacles cost nothing.
    between = _on_the_line(TRACK.length / 8, 0.0)
    assert priced.running(between, CRUISE) == pytest.approx(free.running(between, CRUISE))


def test_a_told_obstacle_is_priced_once_visible_with_its_size():
    """``set_cost_parameters``: an invisible told obstacle costs nothing; a visible one of the
    parked cone's radius costs exactly what a given one there does; a larger one's bump is
    wider (its sigma grows by half the extra radius)."""
    config = TrackCostConfig()
    state = _on_the_line(10.0, 0.3)
    obstacle = _on_the_line(10.0, 0.0)[:2]
    told = TrackCost(TRACK, config, told_obstacles=2)
    free = TrackCost(TRACK, config)
    given = TrackCost(TRACK, config, obstacles=[obstacle.tolist()])
    far = [100.0, 100.0, 0.2, 0.0]
    told.set_cost_parameters([*obstacle, 0.2, 0.0, *far])
    assert told.running(state, CRUISE) == pytest.approx(free.running(state, CRUISE), rel=1e-12)
    told.set_cost_parameters([*obstacle, 0.2, 1.0, *far])
    assert told.running(state, CRUISE) == pytest.approx(given.running(state, CRUISE), rel=1e-12)
    told.set_cost_parameters([*obstacle, 0.4, 1.0, *far])
    sigma, d = config.obstacle_radius + 0.1, math.dist(state[:2], obstacle)
    bump = 0.5 * config.obstacle * math.exp(-(d**2) / (2 * sigma**2))
    extra = told.running(state, CRUISE) - free.running(state, CRUISE)
    assert extra == pytest.approx(bump, rel=1e-6)
    with pytest.raises(ValueError, match="set_cost_parameters"):
        told.set_cost_parameters([0.0, 0.0, 0.2, 1.0])  # one obstacle's values, not two


def test_the_expert_learns_of_an_obstacle_through_its_input_and_plans_round_it():
    """The expert's ``cost_parameters`` input reaches its cost on the next tick (a non-finite
    vector is counted and not handed over), and a plan from 4 m before a told obstacle on
    the centreline passes it with room, where a plan without it drives through it."""
    from diagrams.tasks.driving import DrivingTask

    task = DrivingTask()
    expert = task.make_expert(told_obstacles=1)
    context = expert.CreateDefaultContext()
    start = _on_the_line(10.0, 0.0)
    obstacle = _on_the_line(14.0, 0.0)[:2]
    expert.get_input_port(0).FixValue(context, start)
    port = expert.get_cost_parameters_input_port()
    port.FixValue(context, [math.nan, 0.0, 0.2, 1.0])
    expert.EvalUniquePeriodicDiscreteUpdate(context)
    assert expert.statistics.nonfinite_cost_ticks == 1 and len(expert.solver.cost.told) == 0
    port.FixValue(context, [*obstacle, 0.2, 1.0])
    expert.EvalUniquePeriodicDiscreteUpdate(context)
    np.testing.assert_allclose(expert.solver.cost.told, [[*obstacle, 0.4]])
    guess = np.tile([0.0, 0.11], (expert.config.horizon, 1))
    seen = expert.solver.solve(start, guess, max_iterations=30).states
    expert.solver.cost.set_cost_parameters([*obstacle, 0.2, 0.0])
    blind = expert.solver.solve(start, guess, max_iterations=30).states
    gap = lambda states: float(np.min(np.linalg.norm(states[:, :2] - obstacle, axis=1)))  # noqa: E731
    assert gap(blind) < 0.2 < 0.6 < gap(seen)
    with pytest.raises(RuntimeError, match="cost_parameters"):
        task.make_expert().get_cost_parameters_input_port()
