"""Offline frames of the camera cart-pole: ``render_frames`` renders the frame of each recorded
state with ``CartPoleCameraObservation`` (the frame is a function of the state alone: the poses of
cart, pole and rail), in parallel through the runtime's backends; the label image of every
rendered frame can be checked for novel-object pixels at the same time. ``cached_frames`` keeps
them in a file keyed by everything that determines them, so a rerun renders nothing it has."""

import dataclasses
import functools
import hashlib
from pathlib import Path

import numpy as np

from diagrams.runtime.backends import run_ordered
from diagrams.runtime.cache import ArtifactCache, settings_key
from diagrams.tasks.cartpole_camera import CartPoleCameraObservation
from systems.perception.camera import CameraObservationConfig
from systems.perception.novel_object import NovelObjectSpec
from systems.plants.cartpole import CartPoleParams


@dataclasses.dataclass
class RenderedFrames:
    """Frames rendered from recorded states.

    Attributes:
        frames: ``(S, H, W)`` float32 grayscale frames in [0, 1].
        novel_object_pixels: ``(S,)`` novel-object pixels in each frame's label image (``-1``
            where labels were not rendered).
    """

    frames: np.ndarray
    novel_object_pixels: np.ndarray


class _FrameRenderer:
    """Renders the frame of any state on one camera-observation diagram (one per process)."""

    def __init__(
        self,
        camera: CameraObservationConfig,
        plant_params: CartPoleParams | None,
        novel_object: NovelObjectSpec | None = None,
    ) -> None:
        self.observation = CartPoleCameraObservation(camera, plant_params, with_novel_object=True)
        self.context = self.observation.CreateDefaultContext()
        self.port = self.observation.GetInputPort("state")
        if novel_object is not None:  # visible from t = 0, the context's time
            self.observation.configure_novel_object(self.context, novel_object, 0.0)

    def __call__(self, job: tuple[np.ndarray, bool]) -> tuple[np.ndarray, np.ndarray]:
        """The frames and novel-object pixel counts of ``(states, check_labels)``."""
        states, check_labels = job
        height, width = self.observation.camera_config.frame_shape
        frames = np.empty((len(states), height, width), dtype=np.float32)
        pixels = np.full(len(states), -1, dtype=np.int64)
        for index, state in enumerate(states):
            self.port.FixValue(self.context, state)
            frames[index] = self.observation.current_frame(self.context)
            if check_labels:
                pixels[index] = self.observation.novel_object_pixels(self.context)
        return frames, pixels


def render_frames(
    states: np.ndarray,
    camera: CameraObservationConfig | None = None,
    plant_params: CartPoleParams | None = None,
    check_labels: bool = True,
    workers: int = 1,
    progress: bool = True,
    chunk: int = 500,
    novel_object: NovelObjectSpec | None = None,
) -> RenderedFrames:
    """The camera frame of each state ``(S, 4)``, rendered by ``CartPoleCameraObservation``.

    With ``check_labels`` the label image is rendered too and its novel-object pixels counted
    (the object is in the scene, parked out of view, as in every rollout before ``t'``).
    ``novel_object`` renders that object in view in every frame (for figures and tests).
    ``workers`` workers (``diagrams.runtime.backends``) render chunks of ``chunk`` states; the
    result does not depend on it.
    """
    camera = CameraObservationConfig() if camera is None else camera
    states = np.asarray(states, dtype=float)
    if states.ndim != 2 or states.shape[1] != 4:
        raise ValueError(f"render_frames: states must have shape (S, 4), got {states.shape}")
    jobs = [(states[i : i + chunk], check_labels) for i in range(0, len(states), chunk)]
    make_renderer = functools.partial(_FrameRenderer, camera, plant_params, novel_object)
    description = "render frames" if progress else None
    results = run_ordered(make_renderer, jobs, max(1, workers), description)
    if not results:
        height, width = camera.frame_shape
        return RenderedFrames(np.empty((0, height, width), np.float32), np.empty(0, np.int64))
    return RenderedFrames(
        np.concatenate([r[0] for r in results]), np.concatenate([r[1] for r in results])
    )


def frames_key(
    states: np.ndarray,
    camera: CameraObservationConfig,
    plant_params: CartPoleParams | None,
    check_labels: bool,
) -> str:
    """What the frames of ``states`` depend on: the camera, the plant's geometry, whether labels
    were counted, the renderer's code (``settings_key`` covers the source) and every state's
    exact bits (a frame is never reused for a state it was not rendered from)."""
    states = np.ascontiguousarray(states, dtype=np.float64)
    digest = hashlib.sha256(f"{states.shape}".encode() + states.tobytes()).hexdigest()
    return settings_key(
        camera=camera,
        plant=CartPoleParams() if plant_params is None else plant_params,
        check_labels=bool(check_labels),
        states=digest,
    )


def cached_frames(
    path: Path,
    states: np.ndarray,
    camera: CameraObservationConfig,
    plant_params: CartPoleParams | None = None,
    check_labels: bool = True,
    workers: int = 1,
    progress: bool = True,
    reuse: bool = True,
) -> RenderedFrames:
    """``render_frames`` of ``states``, kept in ``path`` (compressed ``.npz``, written
    atomically) under ``frames_key``: a file whose key differs (other states, camera, plant or
    code) is rendered again and overwritten; ``reuse=False`` always renders."""

    def render() -> dict[str, np.ndarray]:
        rendered = render_frames(
            states, camera, plant_params, check_labels, workers=workers, progress=progress
        )
        return {"frames": rendered.frames, "novel_object_pixels": rendered.novel_object_pixels}

    key = frames_key(states, camera, plant_params, check_labels)
    arrays = ArtifactCache(reuse).arrays(Path(path), key, render)
    return RenderedFrames(arrays["frames"], arrays["novel_object_pixels"])
