"""How the driving world is lit, and a different light per episode.

A learner trained under one light takes every change of light for novelty. ``TrackAppearance``
is the scene's lighting: the sun's direction, strength and colour, the fill light's strength and
the sky's colour. ``TrackAppearance()`` is the nominal one; ``TrackAppearance.draw`` draws one
from ``TrackAppearanceConfig``'s ranges; ``set_track_appearance`` swaps the camera's renderer in
a context for one with that light (``SceneGraph.RemoveRenderer`` and ``AddRenderer`` on the
context: the diagram is not rebuilt, and the other contexts keep theirs).
"""

import dataclasses
import math

import numpy as np
from pydrake.geometry import LightParameter, RenderEngineVtkParams, Rgba

from systems.perception.rasterizer import MakeCallerThreadRenderEngineVtk

RENDERER_NAME = "driving_renderer"
"""The renderer the onboard camera uses."""


@dataclasses.dataclass
class TrackAppearance:
    """The scene's lighting (the defaults: the nominal one every job renders with).

    Attributes:
        sun_direction: The sun's direction of travel in the world (towards the ground).
        sun_intensity: Its strength.
        sun_colour: Its colour (linear RGB in ``[0, 1]``).
        fill_direction: The fill light's direction of travel (a drawn one comes from the side
            opposite the sun, half as steep).
        fill_intensity: The fill light's strength.
        sky: The sky's colour (the renderer's clear colour, RGB in ``[0, 1]``).
    """

    sun_direction: list[float] = dataclasses.field(default_factory=lambda: [0.3, 0.2, -1.0])
    sun_intensity: float = 0.9
    sun_colour: list[float] = dataclasses.field(default_factory=lambda: [1.0, 1.0, 1.0])
    fill_direction: list[float] = dataclasses.field(default_factory=lambda: [-0.5, -0.4, -0.5])
    fill_intensity: float = 0.5
    sky: list[float] = dataclasses.field(default_factory=lambda: [0.65, 0.75, 0.9])

    @staticmethod
    def draw(config: "TrackAppearanceConfig", rng: np.random.Generator) -> "TrackAppearance":
        """A lighting drawn from ``config``'s ranges."""
        config.validate()
        azimuth = math.radians(rng.uniform(*config.sun_azimuth_degrees))
        elevation = math.radians(rng.uniform(*config.sun_elevation_degrees))
        warmth = rng.uniform(*config.warmth)  # > 0: a yellower sun, < 0: a bluer one
        brightness = rng.uniform(*config.sky_brightness)
        level = math.cos(elevation)
        sun = [-level * math.cos(azimuth), -level * math.sin(azimuth), -math.sin(elevation)]
        return TrackAppearance(
            sun_direction=sun,
            fill_direction=[-sun[0], -sun[1], sun[2] / 2.0],
            sun_intensity=float(rng.uniform(*config.sun_intensity)),
            sun_colour=[1.0 - max(-warmth, 0.0), 1.0 - abs(warmth) / 2.0, 1.0 - max(warmth, 0.0)],
            fill_intensity=float(rng.uniform(*config.fill_intensity)),
            sky=[min(1.0, brightness * c) for c in TrackAppearance().sky],
        )

    def renderer_params(self, backend: str = "EGL") -> RenderEngineVtkParams:
        """The camera renderer's parameters under this light: the sun, a fill light from the
        other side (so upright faces are lit from any heading) and a light from the camera
        (upright faces get little of a high sun: an obstacle's colour)."""
        sun = LightParameter(
            type="directional",
            direction=list(self.sun_direction),
            frame="world",
            intensity=self.sun_intensity,
            color=Rgba(*self.sun_colour, 1.0),
        )
        fill = LightParameter(
            type="directional",
            direction=list(self.fill_direction),
            frame="world",
            intensity=self.fill_intensity,
        )
        ahead = LightParameter(
            type="directional", direction=[0.0, 0.0, 1.0], frame="camera", intensity=1.0
        )
        return RenderEngineVtkParams(
            backend=backend, default_clear_color=list(self.sky), lights=[sun, fill, ahead]
        )


@dataclasses.dataclass
class TrackAppearanceConfig:
    """The ranges episodes' lightings are drawn from (each ``[low, high]``).

    Attributes:
        sun_azimuth_degrees: The sun's compass direction.
        sun_elevation_degrees: Its height above the horizon.
        sun_intensity: Its strength.
        warmth: Its colour, from bluer (< 0) to yellower (> 0).
        fill_intensity: The fill light's strength.
        sky_brightness: The sky's colour as a multiple of the nominal one's.
    """

    sun_azimuth_degrees: list[float] = dataclasses.field(default_factory=lambda: [0.0, 360.0])
    sun_elevation_degrees: list[float] = dataclasses.field(default_factory=lambda: [45.0, 80.0])
    sun_intensity: list[float] = dataclasses.field(default_factory=lambda: [0.7, 1.1])
    warmth: list[float] = dataclasses.field(default_factory=lambda: [-0.1, 0.1])
    fill_intensity: list[float] = dataclasses.field(default_factory=lambda: [0.3, 0.6])
    sky_brightness: list[float] = dataclasses.field(default_factory=lambda: [0.85, 1.1])

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        for field in dataclasses.fields(self):
            low, high = getattr(self, field.name)
            if not (math.isfinite(low) and math.isfinite(high) and low <= high):
                raise ValueError(
                    f"TrackAppearanceConfig.{field.name} must be [low, high] with low <= high"
                )
        if not 0.0 < self.sun_elevation_degrees[0] <= self.sun_elevation_degrees[1] <= 90.0:
            raise ValueError("TrackAppearanceConfig.sun_elevation_degrees must lie in (0, 90]")
        if self.sun_intensity[0] < 0 or self.fill_intensity[0] < 0 or self.sky_brightness[0] <= 0:
            raise ValueError(
                "TrackAppearanceConfig.sun_intensity, fill_intensity and sky_brightness must be "
                ">= 0 (sky_brightness > 0)"
            )
        if not -1.0 <= self.warmth[0] <= self.warmth[1] <= 1.0:
            raise ValueError("TrackAppearanceConfig.warmth must lie in [-1, 1]")


def set_track_appearance(
    scene_graph, root_context, appearance: TrackAppearance, backend: str = "EGL"
) -> None:
    """Lights the scene in ``root_context`` as ``appearance`` says: the camera's renderer in
    that context is replaced by one with its lights (the SceneGraph's model and other
    contexts keep theirs)."""
    context = scene_graph.GetMyMutableContextFromRoot(root_context)
    scene_graph.RemoveRenderer(context, RENDERER_NAME)
    scene_graph.AddRenderer(
        context, RENDERER_NAME, MakeCallerThreadRenderEngineVtk(appearance.renderer_params(backend))
    )


__all__ = ["RENDERER_NAME", "TrackAppearance", "TrackAppearanceConfig", "set_track_appearance"]
