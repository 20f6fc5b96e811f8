"""The driving expert job's pictures and report: one logged lap over the track, its lateral
error and steering, the SSGP's prediction error over held-out laps, frames from the car's
camera, and a standalone Meshcat replay."""

import matplotlib.pyplot as plt
import numpy as np
from pydrake.geometry import Meshcat, SceneGraph
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from diagrams.builders import MakeClosedLoopDiagram
from diagrams.runtime.outputs import write_text
from diagrams.tasks.driving import CONTROL_PERIOD, driving_mpc_config
from systems.plants.ssgp_bicycle import OUTPUT_NAMES
from systems.world.track_scene import AddOnboardCamera, add_track_scene


def _lap(config, task, model, obstacles, meshcat=None):
    """One logged lap (at most the trials' length) of the SSGP expert with the obstacle, from
    the first trial's start (a Meshcat recording if given)."""
    expert = task.make_expert(model, obstacles, config.cost, driving_mpc_config(config.horizon))
    loop = MakeClosedLoopDiagram(task, expert, CONTROL_PERIOD, meshcat=meshcat)
    start = task.draw_start(np.random.default_rng((config.seed, 0)))
    simulator = loop.create_simulator(start, initialize=False)
    expert.GetInputPort("enable").FixValue(
        expert.GetMyMutableContextFromRoot(simulator.get_mutable_context()), [1.0]
    )
    if loop.visualizer is not None:
        loop.visualizer.StartRecording()
    simulator.Initialize()
    simulator.AdvanceTo(min(task.track.length / config.cost.target_speed + 0.5, config.duration()))
    if loop.visualizer is not None:
        loop.visualizer.StopRecording()
        loop.visualizer.PublishRecording()
    return loop.logs(simulator.get_context())


def _plot_track(task, logs, obstacles, path) -> None:
    track = task.track
    s = np.linspace(0, track.length, 400)
    figure, axis = plt.subplots(figsize=(8, 4.5))
    for offset, style in ((-track.half_width, "k-"), (track.half_width, "k-"), (0.0, "k:")):
        x, y, _ = track.centreline(s, offset)
        axis.plot(np.append(x, x[0]), np.append(y, y[0]), style, linewidth=1)
    axis.plot(logs["state"][:, 0], logs["state"][:, 1], "C3", label="SSGP-DDP expert")
    for ox, oy in obstacles:
        axis.plot(ox, oy, "o", color="C1", markersize=8, label="obstacle")
    axis.set_aspect("equal")
    axis.set_xlabel("x (m)")
    axis.set_ylabel("y (m)")
    axis.legend(loc="upper right")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def _plot_traces(task, logs, path) -> None:
    states, time = logs["state"], logs["time"]
    figure, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    axes[0].plot(time, task.track.lateral(states[:, 0], states[:, 1]))
    axes[0].axhline(task.track.half_width, color="k", linewidth=0.8)
    axes[0].axhline(-task.track.half_width, color="k", linewidth=0.8)
    axes[0].set_ylabel("lateral error (m)")
    axes[1].plot(time[:-1], logs["control"][:, 0], label="steering")
    axes[1].plot(time[:-1], logs["control"][:, 1], label="throttle")
    axes[1].set_ylabel("command")
    axes[1].set_xlabel("t (s)")
    axes[1].legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def _plot_prediction_error(model, heldout, path) -> None:
    errors = model.accelerations(heldout["inputs"].T).T - heldout["accelerations"]
    time = np.arange(len(errors)) * CONTROL_PERIOD
    figure, axes = plt.subplots(3, 1, figsize=(8, 6), sharex=True)
    for k, name in enumerate(OUTPUT_NAMES):
        axes[k].plot(time, errors[:, k], linewidth=0.6)
        axes[k].set_ylabel(f"{name} error")
    axes[-1].set_xlabel("held-out time (s)")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


class FrameRenderer:
    """The onboard camera over the track with the car at a given state (the scene built once).

    Args:
        task: The driving task (its track).
    """

    def __init__(self, task) -> None:
        builder = DiagramBuilder()
        scene_graph = builder.AddSystem(SceneGraph())
        self._source = builder.AddSystem(ConstantVectorSource(np.zeros(6)))
        geometry = add_track_scene(
            builder, self._source.get_output_port(), scene_graph, task.track, task.obstacles
        )
        self._camera = AddOnboardCamera(builder, scene_graph, geometry)
        self._diagram = builder.Build()
        self._context = self._diagram.CreateDefaultContext()

    def render(self, state: np.ndarray) -> np.ndarray:
        """The RGB frame ``(80, 160, 3)`` with the car at ``state``."""
        source_context = self._source.GetMyMutableContextFromRoot(self._context)
        self._source.get_mutable_source_value(source_context).SetFromVector(state)
        camera_context = self._camera.GetMyContextFromRoot(self._context)
        image = self._camera.color_image_output_port().Eval(camera_context)
        return np.array(image.data)[:, :, :3].copy()


def camera_frames(task, states: np.ndarray) -> list[np.ndarray]:
    """The car's left-camera RGB frames ``(80, 160, 3)`` at each of ``states``."""
    renderer = FrameRenderer(task)
    return [renderer.render(state) for state in states]


def _plot_frames(frames, path) -> None:
    figure, axes = plt.subplots(2, 3, figsize=(9, 3.2))
    for axis, frame in zip(axes.flat, frames, strict=False):
        axis.imshow(frame, interpolation="nearest")
        axis.axis("off")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def driving_figures(config, task, model, heldout, obstacles, output) -> None:
    """Writes ``track.png``, ``traces.png``, ``ssgp_prediction_error.png``, ``frames.png``
    and ``replay.html`` into ``output``."""
    meshcat = Meshcat()
    logs = _lap(config, task, model, obstacles, meshcat)
    # The whole oval from above its long side (Meshcat's default view sees a corner of it).
    half_width = task.track.half_straight + task.track.radius
    meshcat.SetCameraPose([0.0, -0.8 * half_width, 0.9 * half_width], [0.0, 0.0, 0.0])
    meshcat.SetProperty("/Grid", "visible", False)
    write_text(output / "replay.html", meshcat.StaticHtml())
    _plot_track(task, logs, obstacles, output / "track.png")
    _plot_traces(task, logs, output / "traces.png")
    _plot_prediction_error(model, heldout, output / "ssgp_prediction_error.png")
    picks = np.linspace(0, len(logs["state"]) - 1, 6).astype(int)
    if len(obstacles):
        picks[-1] = _approach_index(logs["state"], obstacles[0])
    _plot_frames(camera_frames(task, logs["state"][picks]), output / "frames.png")


def _approach_index(states: np.ndarray, obstacle, distance: float = 4.0) -> int:
    """The tick, before the closest pass, nearest to ``distance`` m from ``obstacle``."""
    gaps = np.hypot(states[:, 0] - obstacle[0], states[:, 1] - obstacle[1])
    before = gaps[: int(np.argmin(gaps)) + 1]
    return int(np.argmin(np.abs(before - distance)))


def plot_online_errors(errors: dict, friction: float, fitted_friction: float, path) -> None:
    """The first online-study trial's prediction error over time (a 1 s moving RMS), the
    frozen model against the learning one: ``errors`` maps each arm to ``(n, 3)`` errors."""
    window = int(round(1.0 / CONTROL_PERIOD))
    figure, axes = plt.subplots(len(OUTPUT_NAMES), 1, figsize=(8, 6), sharex=True)
    for arm, values in errors.items():
        squared = np.asarray(values) ** 2
        width = max(1, min(window, len(squared)))
        kernel = np.ones(width) / width
        time = np.arange(len(squared)) * CONTROL_PERIOD
        for k, axis in enumerate(axes):
            moving = np.sqrt(np.convolve(squared[:, k], kernel, mode="same"))
            axis.plot(time, moving, label=f"{arm} model")
    for axis, name in zip(axes, OUTPUT_NAMES, strict=True):
        axis.set_ylabel(f"{name} RMS error")
    axes[0].set_title(
        f"One-step prediction error, car friction {friction:g} (fitted at {fitted_friction:g})"
    )
    axes[0].legend(loc="upper right")
    axes[-1].set_xlabel("time (s)")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


__all__ = ["FrameRenderer", "camera_frames", "driving_figures", "plot_online_errors"]
