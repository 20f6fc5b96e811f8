"""The driving expert's speed figures for ``safe-mpc-benchmark --sections driving``.

* ``drive_mpc_update_ms``: median wall time of one expert tick on the SSGP model (the job's
  default: 60 frequencies per acceleration, N = 75), along a lap from a seeded start, the
  cold first tick excluded; ``drive_mpc_update_p90_ms`` its 90th percentile;
  ``drive_mpc_update_true_model_ms`` the same expert on the true bicycle (compiled dynamics,
  symbolic Jacobians), run in the same process as the baseline.
* ``drive_render_ms``: median of one 160 x 80 RGB frame of the onboard camera (EGL) at the
  lap's states.
* ``drive_expert_realtime_factor``: simulated seconds over wall seconds of that lap (plant,
  expert and loggers under the Simulator).
"""

import time

import numpy as np

from diagrams.experiments.driving.data import DrivingDataConfig, collect_driving_data
from diagrams.experiments.driving.report import FrameRenderer
from diagrams.expert_rollout import ExpertRollout
from diagrams.tasks.driving import DrivingTask, driving_mpc_config
from systems.learning.ssgp import SsgpConfig
from systems.plants.ssgp_bicycle import SsgpBicycleModel

SSGP = SsgpConfig(frequencies=60, fit_iterations=60)
"""The drive-expert job's default learned model."""


def _lap(task, model) -> tuple[list[float], float, np.ndarray]:
    expert = task.make_expert(model, (), None, driving_mpc_config())
    rollout = ExpertRollout(task, expert, 0.02, task.simulator_config())
    start = task.draw_start(np.random.default_rng(0))
    duration = task.track.length / 5.0  # one lap at the target speed
    started = time.perf_counter()
    episode = rollout.run(start, duration)
    wall = time.perf_counter() - started
    return list(episode.solve_ms[1:]), duration / wall, episode.logs["state"]


def benchmark_driving() -> dict:
    """The keys above (see the module docstring)."""
    task = DrivingTask()
    data = collect_driving_data(task, DrivingDataConfig(runs=1, duration=20.0), stream=0)
    model = SsgpBicycleModel(SSGP)
    model.fit(data["inputs"], data["accelerations"])
    ssgp_ticks, realtime, states = _lap(task, model)
    true_ticks, _, _ = _lap(task, None)
    picks = states[np.linspace(0, len(states) - 1, 60).astype(int)]
    return {
        "drive_mpc_update_ms": float(np.median(ssgp_ticks)),
        "drive_mpc_update_p90_ms": float(np.percentile(ssgp_ticks, 90)),
        "drive_mpc_update_true_model_ms": float(np.median(true_ticks)),
        "drive_render_ms": _render_ms(task, picks),
        "drive_expert_realtime_factor": float(realtime),
    }


def _render_ms(task, states: np.ndarray) -> float:
    """Median milliseconds of one frame, the scene built once (``camera_frames`` per state
    would time the build)."""
    renderer = FrameRenderer(task)
    renderer.render(states[0])
    times = []
    for state in states:
        started = time.perf_counter()
        renderer.render(state)
        times.append((time.perf_counter() - started) * 1e3)
    return float(np.median(times))


__all__ = ["benchmark_driving"]
