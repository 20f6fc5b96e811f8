"""Standalone Meshcat replays of hybrid rollouts, with the driver shown.

A replay reruns one ``RolloutSpec`` on a rollout built by the job's own factory (so it is the
rollout the study scored), then plays its logged states through a visualisation diagram: the
task's geometry on a SceneGraph, the novel object where the disturbance brings one, and
Drake's ``MeshcatVisualizer`` recording one frame per control tick. A shell around the cart
shows who drives: blue while the learner does, red from the tick the expert takes over. The
recording is written as one self-contained HTML file (``Meshcat.StaticHtml``) that any browser
opens offline.
"""

import dataclasses
import logging
import math
from pathlib import Path

import numpy as np
from pydrake.geometry import (
    Box,
    Meshcat,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    Rgba,
    Role,
    SceneGraph,
)
from pydrake.math import RigidTransform
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from diagrams.algorithms.threshold import EVALUATION_TAG
from diagrams.disturbances import NovelObjectAppears
from diagrams.runtime.outputs import write_text
from diagrams.runtime.pool import RolloutSpec, rollout_draws, run_spec
from systems.perception.novel_object import NovelObject
from systems.switch import EXPERT

_LOG = logging.getLogger(__name__)

DRIVER_PATH = "/driver"
"""Meshcat path of the driver shell (children ``learner`` and ``expert``)."""

DRIVER_COLOURS = {"learner": Rgba(0.1, 0.45, 1.0, 1.0), "expert": Rgba(0.95, 0.1, 0.05, 1.0)}
"""The shell's colour per driver."""


@dataclasses.dataclass(frozen=True)
class DriverShell:
    """Where the driver shell sits: a box around the body that ``position(state)`` places."""

    size: tuple[float, float, float] = (0.44, 0.24, 0.24)  # the cart-pole's cart, slightly larger
    state_index: int = 0  # the cart's x

    def pose(self, state: np.ndarray) -> RigidTransform:
        return RigidTransform([float(state[self.state_index]), 0.0, 0.0])


@dataclasses.dataclass
class Replay:
    """One replayed rollout: what it shows and what happened."""

    name: str
    caption: str
    path: Path
    success: bool
    handover_time: float
    disturbance_time: float


def _scene(task, meshcat: Meshcat, disturbance, role: Role):
    """The visualisation diagram: the task's geometry from a state source, the novel object
    if ``disturbance`` brings one, a MeshcatVisualizer of ``role`` (no periodic publishing)."""
    builder = DiagramBuilder()
    scene_graph = builder.AddNamedSystem("scene_graph", SceneGraph())
    state = builder.AddNamedSystem("state", ConstantVectorSource(np.zeros(task.num_states)))
    task.add_geometry(builder, state.get_output_port(), scene_graph)
    novel = None
    if isinstance(disturbance, NovelObjectAppears):
        novel = NovelObject.AddToBuilder(builder, scene_graph)
    params = MeshcatVisualizerParams(
        role=role, publish_period=math.inf, delete_on_initialization_event=False
    )
    MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat, params)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    if novel is not None:
        novel.configure(context, disturbance.spec, disturbance.time)
    return diagram, context, state


def write_replay(
    rollout,
    spec: RolloutSpec,
    path: str | Path,
    name: str,
    caption: str,
    shell: DriverShell | None = None,
    meshcat: Meshcat | None = None,
) -> Replay:
    """Reruns ``spec`` and writes its Meshcat replay to ``path`` (one HTML file).

    The perception-role geometry is shown when the disturbance brings a novel object (the
    object has no illustration role: only cameras, and this replay, see it).
    """
    shell = DriverShell() if shell is None else shell
    result, disturbance = _episode(rollout, spec)
    meshcat = _fresh(Meshcat() if meshcat is None else meshcat)
    diagram, context, state = _scene(rollout.task, meshcat, disturbance, _role(disturbance))
    _record(meshcat, diagram, context, state, result.logs, rollout.period, shell)
    _frame_view(meshcat)
    write_text(path, meshcat.StaticHtml())
    return Replay(
        name=name,
        caption=caption,
        path=Path(path),
        success=bool(result.success),
        handover_time=float(result.handover_time),
        disturbance_time=float(disturbance.time),
    )


@dataclasses.dataclass
class _ExpertEpisode:
    """An expert-alone episode in the shape a replay reads (the expert drives every tick)."""

    logs: dict
    success: bool
    handover_time: float = 0.0


def _episode(rollout, spec: RolloutSpec):
    """``(episode, disturbance)`` of ``spec`` on a ``HybridRollout`` or an ``ExpertRollout``
    (which has no switch: its logs get a ``mode`` of the expert at every tick)."""
    if hasattr(rollout, "switch"):
        return run_spec(rollout, spec)
    start, disturbance, _ = rollout_draws(rollout.task, spec)
    episode = rollout.run(start, spec.duration, disturbance)
    logs = dict(episode.logs)
    logs["mode"] = np.full(logs["control"].shape[0], float(EXPERT))
    return _ExpertEpisode(logs, bool(episode.success)), disturbance


def _fresh(meshcat: Meshcat) -> Meshcat:
    meshcat.Delete()
    meshcat.DeleteRecording()
    return meshcat


def _role(disturbance) -> Role:
    """Perception geometry where a novel object comes (it has no illustration role)."""
    return Role.kPerception if isinstance(disturbance, NovelObjectAppears) else Role.kIllustration


def _frame_view(meshcat: Meshcat) -> None:
    """The camera in front of the rail; no grid (the pole hangs below its plane) or axes."""
    meshcat.SetProperty("/Grid", "visible", False)
    meshcat.SetProperty("/Axes", "visible", False)
    meshcat.SetCameraPose([0.0, -4.5, 0.8], [0.0, 0.0, 0.0])


def _record(meshcat, diagram, context, state, logs, period: float, shell: DriverShell) -> None:
    """One animation frame per control tick: the geometry's poses, the shell and its colour."""
    frames_per_second = 1.0 / period
    for driver, colour in DRIVER_COLOURS.items():
        meshcat.SetObject(f"{DRIVER_PATH}/{driver}", Box(*shell.size), colour)
    meshcat.StartRecording(frames_per_second, set_visualizations_while_recording=False)
    animation = meshcat.get_mutable_recording()
    source_context = state.GetMyContextFromRoot(context)
    count = logs["mode"].shape[0]
    for tick in range(count):
        # Meshcat's frame is floor(time * fps): a hair past the tick keeps 0.06 s in frame 3.
        time, x = float(logs["time"][tick]) + 1e-6 * period, logs["state"][tick]
        context.SetTime(time)
        state.get_mutable_source_value(source_context).SetFromVector(x)
        diagram.ForcedPublish(context)
        frame = animation.frame(time)
        animation.SetTransform(frame, DRIVER_PATH, shell.pose(x))
        expert = bool(logs["mode"][tick] == EXPERT)
        animation.SetProperty(frame, f"{DRIVER_PATH}/expert", "visible", expert)
        animation.SetProperty(frame, f"{DRIVER_PATH}/learner", "visible", not expert)
    meshcat.StopRecording()
    meshcat.PublishRecording()


def representative_specs(
    outcomes: dict, seed: int, disturbance, window, duration: float
) -> list[tuple[str, str, RolloutSpec]]:
    """``(name, caption, spec)`` of three of a threshold study's evaluation trials (``outcomes``
    by arm, as ``study_scenario`` returns them; ``seed`` the evaluation's): the learned
    threshold handing over after the disturbance (its first such trial that succeeds, else its
    first hand-over), the learner alone failing (its first failure) and the expert alone on
    the hand-over's trial."""
    learned, alone = outcomes["learned"], outcomes["learner_only"]
    handovers = [k for k, o in enumerate(learned) if o.handover_delay >= 0]
    handover = next((k for k in handovers if learned[k].success), handovers[0] if handovers else 0)
    caption = "the learned threshold hands over after the disturbance"
    if not handovers:
        caption = "the learned threshold (no evaluation trial handed over)"
    failure = next((k for k, o in enumerate(alone) if not o.success), 0)

    def spec(arm: str, trial: int) -> RolloutSpec:
        return RolloutSpec(
            threshold=float(outcomes[arm][trial].threshold),
            seed_words=(seed, EVALUATION_TAG, trial),
            disturbance=disturbance,
            disturbance_time_range=tuple(window),
            duration=duration,
            armed_from_start=arm == "expert_only",
        )

    return [
        ("handover", caption, spec("learned", handover)),
        ("learner_only", "the learner alone (threshold inf)", spec("learner_only", failure)),
        ("expert_only", "the expert alone on the hand-over's trial", spec("expert_only", handover)),
    ]


def write_replays(
    rollout, chosen: list[tuple[str, str, RolloutSpec]], output: str | Path
) -> list[Replay]:
    """``replay_<name>.html`` in ``output`` for each ``(name, caption, spec)``, on one Meshcat
    (none written, with a warning, if Meshcat cannot start: it needs a free local port)."""
    try:
        meshcat = Meshcat()
    except RuntimeError as error:
        _LOG.warning("Meshcat unavailable (%s); no replays", error)
        return []
    return [
        write_replay(
            rollout, spec, Path(output) / f"replay_{name}.html", name, caption, meshcat=meshcat
        )
        for name, caption, spec in chosen
    ]


def replay_section(replays: list[Replay]) -> str:
    """The report's lines naming each replay and what happens in it (none: no lines)."""
    if not replays:
        return ""
    lines = [
        "## Replays (open in a browser; the shell round the cart: blue learner, red expert)",
        "",
    ]
    for replay in replays:
        handover = (
            f"the expert drives from {replay.handover_time:.2f} s"
            if math.isfinite(replay.handover_time)
            else "the learner drives throughout"
        )
        outcome = "succeeds" if replay.success else "fails"
        lines.append(
            f"- `{replay.path.name}`: {replay.caption}; disturbance at"
            f" {replay.disturbance_time:.2f} s, {handover}, {outcome}"
        )
    return "\n".join(lines) + "\n"
