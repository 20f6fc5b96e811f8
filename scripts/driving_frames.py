"""The driving world's camera picture: what the car's left camera sees as an obstacle appears.

The true-model expert drives from 20 m before a cone that appears 10 m before it; the expert is
told of it through its ``cost_parameters`` input (``TrackObstacle``'s ``obstacle`` output). The
picture shows six frames (the start, the tick before the cone appears, its first frame, then
every second while the car closes on it and passes), each with the cone's distance ahead.

    python scripts/driving_frames.py docs/images/driving_frames.png
"""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from pydrake.geometry import SceneGraph  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402
from pydrake.systems.framework import DiagramBuilder  # noqa: E402
from pydrake.systems.primitives import LogVectorOutput  # noqa: E402

from diagrams.tasks.driving import CONTROL_PERIOD, DrivingTask  # noqa: E402
from systems.world.track_obstacle import TrackObstacle, TrackObstacleSpec  # noqa: E402
from systems.world.track_scene import OBSTACLE_LABEL, AddOnboardCamera, add_track_scene  # noqa: E402

OBSTACLE_ARC_LENGTH = 35.0  # near the far straight's end: in view from 10 m
APPEAR_DISTANCE = 10.0
START_BEFORE = 20.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("output", type=Path)
    args = parser.parse_args()
    task = DrivingTask()
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem("plant", task.make_plant())
    state = task.state_output(plant)
    expert = builder.AddNamedSystem("expert", task.make_expert(told_obstacles=1))
    builder.Connect(state, expert.get_input_port(0))
    builder.Connect(expert.get_control_output_port(), task.control_input(plant))
    scene_graph = builder.AddNamedSystem("scene_graph", SceneGraph())
    geometry = add_track_scene(builder, state, scene_graph, task.track)
    obstacle = TrackObstacle.AddToBuilder(builder, state, scene_graph, task.track)
    builder.Connect(obstacle.get_obstacle_output_port(), expert.get_cost_parameters_input_port())
    camera = AddOnboardCamera(builder, scene_graph, geometry)
    logger = LogVectorOutput(state, builder, CONTROL_PERIOD)
    diagram = builder.Build()

    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    spec = TrackObstacleSpec(
        "cone", 0.2, 0.5, [1.0, 0.4, 0.0], OBSTACLE_ARC_LENGTH, 0.0, APPEAR_DISTANCE
    )
    obstacle.configure(context, spec)
    x, y, heading = task.track.centreline(np.array([OBSTACLE_ARC_LENGTH - START_BEFORE]))
    plant.GetMyMutableContextFromRoot(context).SetContinuousState(
        [x[0], y[0], heading[0], 5.0, 0.0, 0.0]
    )
    simulator.AdvanceTo((START_BEFORE + 6.0) / 5.0)
    states = logger.FindLog(context).data().T

    ahead = OBSTACLE_ARC_LENGTH - task.track.arc_length(states[:, 0], states[:, 1])
    appear = int(np.argmax(ahead <= APPEAR_DISTANCE))
    ticks_per_second = round(1.0 / CONTROL_PERIOD)
    picks = [0, appear - 1, appear] + [appear + k * ticks_per_second for k in (1, 2, 3)]
    figure, axes = plt.subplots(2, 3, figsize=(9, 3.4))
    plant_context = plant.GetMyMutableContextFromRoot(context)
    camera_context = camera.GetMyContextFromRoot(context)
    for axis, tick in zip(axes.flat, picks, strict=True):
        plant_context.SetContinuousState(states[min(tick, len(states) - 1)])
        image = np.array(camera.color_image_output_port().Eval(camera_context).data)[..., :3]
        labels = np.array(camera.label_image_output_port().Eval(camera_context).data)[..., 0]
        seen = int(np.count_nonzero(labels == int(OBSTACLE_LABEL)))
        axis.imshow(image, interpolation="nearest")
        distance = ahead[min(tick, len(states) - 1)]
        axis.set_title(f"{distance:.1f} m before the cone, {seen} px", fontsize=8)
        axis.axis("off")
    figure.tight_layout()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.output, dpi=120)
    gap = np.min(np.hypot(states[:, 0] - obstacle_xy(task)[0], states[:, 1] - obstacle_xy(task)[1]))
    print(f"wrote {args.output}; the expert passed the cone's centre at {gap:.2f} m")


def obstacle_xy(task: DrivingTask) -> tuple[float, float]:
    x, y, _ = task.track.centreline(np.array([OBSTACLE_ARC_LENGTH]))
    return float(x[0]), float(y[0])


if __name__ == "__main__":
    main()
