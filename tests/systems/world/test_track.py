"""The oval's geometry: centreline, lateral distance, heading and arc length agree."""

import math

import numpy as np
import pytest
from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, InitializeAutoDiff

from systems.world.track import OvalTrack, OvalTrackConfig

TRACK = OvalTrack()
ARC_LENGTHS = np.linspace(0.0, TRACK.length, 400, endpoint=False)


def test_length_is_two_straights_and_a_circle():
    assert TRACK.length == pytest.approx(2 * 11.52 + 2 * math.pi * 6.155)
    assert 61.0 < TRACK.length < 62.0  # AutoRally's stadium: about 61.7 m


@pytest.mark.parametrize("offset", [0.0, -1.2, 1.5])
def test_centreline_offsets_have_that_lateral_distance_and_arc_length(offset):
    x, y, _ = TRACK.centreline(ARC_LENGTHS, offset)
    np.testing.assert_allclose(TRACK.lateral(x, y), offset, atol=1e-12)
    np.testing.assert_allclose(TRACK.arc_length(x, y), ARC_LENGTHS, atol=1e-9)


def test_heading_is_the_centreline_tangent_counter_clockwise():
    x, y, heading = TRACK.centreline(ARC_LENGTHS)
    step = 1e-6
    x2, y2, _ = TRACK.centreline(ARC_LENGTHS + step)
    np.testing.assert_allclose(np.arctan2(y2 - y, x2 - x), heading, atol=1e-5)
    np.testing.assert_allclose(TRACK.heading(x, y), heading, atol=1e-12)
    # counter-clockwise: the tangent turns left, the signed area is positive
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0


def test_heading_error_terms_are_those_of_the_wrapped_angle():
    rng = np.random.default_rng(3)
    s = rng.uniform(0, TRACK.length, 50)
    x, y, heading = TRACK.centreline(s, rng.uniform(-1.5, 1.5, 50))
    yaw = heading + rng.uniform(-3, 3, 50)
    sin_e, cos_e = TRACK.heading_error_terms(x, y, yaw)
    np.testing.assert_allclose(sin_e, np.sin(yaw - heading), atol=1e-12)
    np.testing.assert_allclose(cos_e, np.cos(yaw - heading), atol=1e-12)


def test_lateral_distance_has_autodiff_gradients_equal_to_finite_differences():
    for point in ([3.0, -6.0], [7.5, 2.0], [-8.0, -3.0], [-2.0, 5.5]):
        values = InitializeAutoDiff(np.array(point))[:, 0]
        lateral = np.asarray(TRACK.lateral(values[0], values[1]), dtype=object).item()
        assert isinstance(lateral, AutoDiffXd)
        gradient = ExtractGradient(np.array([lateral]))[0]
        step = 1e-6
        numeric = [
            (
                TRACK.lateral(*(np.array(point) + step * e))
                - TRACK.lateral(*(np.array(point) - step * e))
            )
            / (2 * step)
            for e in np.eye(2)
        ]
        np.testing.assert_allclose(gradient, numeric, atol=1e-8)


def test_on_track_and_errors():
    assert TRACK.is_on_track(0.0, -6.155)
    assert not TRACK.is_on_track(0.0, -6.155 - 1.7)
    with pytest.raises(ValueError, match="centre segment"):
        TRACK.lateral(0.0, 0.0)
    with pytest.raises(ValueError, match="width"):
        OvalTrack(OvalTrackConfig(width=13.0))
    with pytest.raises(ValueError, match="straight_length"):
        OvalTrack(OvalTrackConfig(straight_length=-1.0))
