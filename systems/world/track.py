"""The stadium oval's geometry: centreline, arc length, signed lateral distance and heading.

One module that the driving expert's cost, the success test, the world's meshes and the figures
share. The oval (AutoRally's simulated stadium track) is
two semicircles whose centres lie ``straight_length`` apart on the world ``x`` axis, joined by
two straights; the centreline has radius ``centreline_radius`` around the segment between the
centres. The car drives counter-clockwise (seen from above, ``+z`` up), so the inside of the
track is on its left.

For a point ``p`` let ``q`` be the nearest point of the centre segment
``[(-L/2, 0), (L/2, 0)]`` and ``r = |p - q|``; then

- the signed lateral distance is ``lateral = r - R`` (positive towards the outside, i.e. to
  the car's right; the track's borders sit at ``+-half_width``),
- the centreline's direction of travel at the nearest centreline point is the radial unit
  vector ``u = (p - q) / r`` turned by +90 degrees: ``t = (-u_y, u_x)``, so its heading ``h``
  has ``cos h = -u_y`` and ``sin h = u_x``.

``r`` is the distance to a segment, which is continuously differentiable away from the segment
itself (the straights join the arcs with matching tangents), so the expert's cost on
``lateral`` and on the heading error ``(sin e, 1 - cos e)``, ``e = yaw - h``, is smooth where a
car can be. The formulas are written once over the scalar type (floats, numpy arrays,
``AutoDiffXd`` and ``symbolic.Expression`` object arrays), with the heading error's sine and
cosine from products of ``u`` and the yaw's, never an ``atan2``.
"""

import dataclasses
import math
from typing import Any

import numpy as np
from pydrake.math import max as drake_max
from pydrake.math import min as drake_min

from systems.validation import check_positive


@dataclasses.dataclass
class OvalTrackConfig:
    """The stadium oval's dimensions (m). Defaults: AutoRally's simulated track.

    Attributes:
        straight_length: Distance between the two semicircles' centres (the straights' length).
        centreline_radius: Radius of the centreline around the centre segment.
        width: Drivable width (the borders sit at ``+-width / 2`` from the centreline).
        border_radius: Radius of the dark border tubes (drawn only).
    """

    straight_length: float = 11.52  # AutoRally's stadium: centres 11.52 m apart
    centreline_radius: float = 6.155  # midway between the 4.48 m and 7.83 m borders
    width: float = 3.35  # 7.83 - 4.48: the drivable band between the tubes' centres
    border_radius: float = 0.075  # the tubes are about 0.15 m in diameter

    def validate(self) -> None:
        """Raises ValueError naming the first bad field."""
        check_positive(
            "OvalTrackConfig",
            straight_length=self.straight_length,
            centreline_radius=self.centreline_radius,
            width=self.width,
            border_radius=self.border_radius,
        )
        if self.width / 2.0 >= self.centreline_radius:
            raise ValueError(
                "OvalTrackConfig.width must be below twice centreline_radius (the inner border "
                f"would cross the centre segment), got width {self.width} and radius "
                f"{self.centreline_radius}"
            )


def _is_float(value: Any) -> bool:
    return np.asarray(value).dtype != object


class OvalTrack:
    """The oval's geometry (see the module docstring).

    Args:
        config: The dimensions (default ``OvalTrackConfig()``).
    """

    def __init__(self, config: OvalTrackConfig | None = None) -> None:
        self.config = OvalTrackConfig() if config is None else dataclasses.replace(config)
        self.config.validate()
        self.half_straight = self.config.straight_length / 2.0
        self.radius = self.config.centreline_radius
        self.half_width = self.config.width / 2.0

    @property
    def length(self) -> float:
        """The centreline's length (m): two straights and a full circle."""
        return 2.0 * self.config.straight_length + 2.0 * math.pi * self.radius

    def radial(self, x: Any, y: Any) -> tuple[Any, Any, Any]:
        """``(r, u_x, u_y)``: the distance from the centre segment and the unit vector from
        its nearest point, for any scalar type and broadcast shapes.

        Raises:
            ValueError: a float point on the centre segment itself (``r = 0``: no direction).
        """
        x, y = np.asarray(x), np.asarray(y)
        if _is_float(x) and _is_float(y):
            nearest = np.clip(x, -self.half_straight, self.half_straight)
        else:
            nearest = np.vectorize(
                lambda value: drake_min(drake_max(value, -self.half_straight), self.half_straight),
                otypes=[object],
            )(x)
        dx, dy = x - nearest, y
        r = np.sqrt(dx * dx + dy * dy)
        if _is_float(r) and np.any(r == 0.0):
            raise ValueError("OvalTrack: a point on the centre segment has no track direction")
        return r, dx / r, dy / r

    def lateral(self, x: Any, y: Any) -> Any:
        """Signed distance from the centreline (m): positive outside (the car's right)."""
        r, _, _ = self.radial(x, y)
        return r - self.radius

    def heading_error_terms(self, x: Any, y: Any, yaw: Any) -> tuple[Any, Any]:
        """``(sin e, cos e)`` of the heading error ``e = yaw - h`` (``h``: the centreline's
        direction of travel at the nearest centreline point)."""
        _, ux, uy = self.radial(x, y)
        cos_h, sin_h = -uy, ux
        sin_yaw, cos_yaw = np.sin(yaw), np.cos(yaw)
        return sin_yaw * cos_h - cos_yaw * sin_h, cos_yaw * cos_h + sin_yaw * sin_h

    def heading(self, x: Any, y: Any) -> np.ndarray:
        """The centreline's heading (rad, in ``(-pi, pi]``) at the nearest centreline point
        (floats only; the cost uses ``heading_error_terms``)."""
        _, ux, uy = self.radial(x, y)
        return np.arctan2(ux, -uy)

    def arc_length(self, x: Any, y: Any) -> np.ndarray:
        """Arc length (m, in ``[0, length)``) of the nearest centreline point, from the
        start line: the bottom straight's midpoint ``(0, -R)``, counting counter-clockwise
        (floats only)."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        half, radius, straight = self.half_straight, self.radius, self.config.straight_length
        # angle around the right centre from -pi/2 (bottom) counter-clockwise, and the left's
        right_angle = np.arctan2(y, x - half) + math.pi / 2.0
        left_angle = np.arctan2(y, x + half) - math.pi / 2.0
        left_angle = np.where(left_angle < 0.0, left_angle + 2.0 * math.pi, left_angle)
        s = np.where(
            x > half,
            half + radius * right_angle,
            np.where(
                x < -half,
                half + radius * math.pi + straight + radius * left_angle,
                np.where(y < 0.0, x, half + radius * math.pi + (half - x)),
            ),
        )
        return np.mod(s, self.length)

    def centreline(self, s: Any, offset: Any = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(x, y, heading)`` of the point at arc length ``s`` (m) shifted ``offset`` (m,
        positive outside) across the track (floats, any shape)."""
        s = np.mod(np.asarray(s, dtype=float), self.length)
        half, radius, straight = self.half_straight, self.radius, self.config.straight_length
        arc = math.pi * radius
        bounds = np.cumsum([half, arc, straight, arc])  # bottom right half, right arc, top, left
        r = radius + np.asarray(offset, dtype=float)
        x = np.empty(np.broadcast(s, r).shape)
        y = np.empty_like(x)
        heading = np.empty_like(x)
        s, r = np.broadcast_arrays(s, r)
        bottom_right = s < bounds[0]
        right = (s >= bounds[0]) & (s < bounds[1])
        top = (s >= bounds[1]) & (s < bounds[2])
        left = (s >= bounds[2]) & (s < bounds[3])
        bottom_left = s >= bounds[3]
        x[bottom_right], y[bottom_right] = s[bottom_right], -r[bottom_right]
        heading[bottom_right] = 0.0
        angle = (s[right] - bounds[0]) / radius - math.pi / 2.0
        x[right] = half + r[right] * np.cos(angle)
        y[right] = r[right] * np.sin(angle)
        heading[right] = angle + math.pi / 2.0
        x[top], y[top] = half - (s[top] - bounds[1]), r[top]
        heading[top] = math.pi
        angle = (s[left] - bounds[2]) / radius + math.pi / 2.0
        x[left] = -half + r[left] * np.cos(angle)
        y[left] = r[left] * np.sin(angle)
        heading[left] = angle + math.pi / 2.0
        x[bottom_left] = -half + (s[bottom_left] - bounds[3])
        y[bottom_left] = -r[bottom_left]
        heading[bottom_left] = 0.0
        return x, y, np.arctan2(np.sin(heading), np.cos(heading))

    def is_on_track(self, x: Any, y: Any, margin: float = 0.0) -> np.ndarray:
        """Whether the point lies within the borders less ``margin`` (m) (floats only)."""
        return np.abs(self.lateral(x, y)) <= self.half_width - margin


__all__ = ["OvalTrack", "OvalTrackConfig"]
