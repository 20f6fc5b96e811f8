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
