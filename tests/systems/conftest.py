"""Fixtures shared by the systems' tests."""

import numpy as np
import pytest

from systems.plants.bicycle import BicycleParams, body_accelerations


@pytest.fixture(scope="session")
def bicycle_samples():
    """``samples(count, seed)``: GP inputs ``(count, 5)`` spread over the bicycle's operating
    range and the true bicycle's accelerations ``(count, 3)`` at them."""

    def samples(count, seed):
        rng = np.random.default_rng(seed)
        velocity = np.stack(
            [rng.uniform(3, 7, count), rng.normal(0, 0.3, count), rng.normal(0, 1.0, count)]
        )
        controls = np.stack([rng.uniform(-1, 1, count), rng.uniform(-0.5, 0.8, count)])
        accelerations = body_accelerations(velocity, controls, BicycleParams().as_vector())
        return np.vstack([velocity, controls]).T, accelerations.T

    return samples
