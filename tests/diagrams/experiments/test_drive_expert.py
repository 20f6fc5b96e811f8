"""The driving expert job on its tiny config, and the driving task built from the generic core
alone."""

import json
import subprocess
import sys

import pytest

from diagrams.experiments import drive_expert

DRIVING_FILES = (
    "systems/plants/bicycle.py",
    "systems/plants/ssgp_bicycle.py",
    "systems/learning/ssgp.py",
    "systems/world/track.py",
    "systems/world/track_scene.py",
    "systems/control/excitation.py",
    "diagrams/tasks/driving.py",
    "diagrams/tasks/driving_cost.py",
    "diagrams/experiments/driving/data.py",
    "diagrams/experiments/driving/report.py",
    "diagrams/experiments/driving/online.py",
    "systems/learning/online_ssgp.py",
    "diagrams/experiments/drive_expert.py",
    "diagrams/scenarios/drive_expert.yaml",
)
"""What the driving task needed beyond the generic core (shown in the README)."""


def test_the_driving_task_builds_from_the_generic_core_without_the_cart_pole():
    # A fresh interpreter: build the task, its expert loop and a rollout, then list what got
    # imported; no cart-pole (or camera cart-pole, or pendulum) module may be among them.
    code = (
        "import sys, numpy as np\n"
        "from diagrams.tasks.driving import DrivingTask\n"
        "from diagrams.expert_rollout import ExpertRollout\n"
        "task = DrivingTask()\n"
        "rollout = ExpertRollout(task, task.make_expert(), 0.02, task.simulator_config())\n"
        "episode = rollout.run(task.draw_start(np.random.default_rng(0)), 1.0)\n"
        "assert episode.success, episode\n"
        "print('\\n'.join(sorted(sys.modules)))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    modules = result.stdout.split()
    assert "diagrams.tasks.driving" in modules
    specific = [m for m in modules if any(word in m for word in ("cartpole", "pendulum", "vision"))]
    assert specific == []


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    output = tmp_path_factory.mktemp("drive")
    drive_expert.main(["--config_name", "tiny", "--output", str(output), "--quiet"])
    return output


def test_tiny_job_writes_its_outputs(tiny_run):
    for name in (
        "metrics.json",
        "timings.json",
        "config.yaml",
        "report.md",
        "track.png",
        "traces.png",
        "ssgp_prediction_error.png",
        "frames.png",
        "replay.html",
        "ssgp_online_error.png",
    ):
        assert (tiny_run / name).stat().st_size > 0, name
    metrics = json.loads((tiny_run / "metrics.json").read_text())
    assert set(metrics["driving"]) == {"ssgp", "true"}
    for conditions in metrics["driving"].values():
        assert set(conditions) == {"free", "obstacle"}
        for summary in conditions.values():
            assert summary["trials"] == 1 and 0 <= summary["successes"] <= 1
    rmse = metrics["identification"]["heldout_rmse"]
    assert set(rmse) == {"ssgp", "linear_regression", "mis_set_bicycle"}
    assert metrics["identification"]["incremental_vs_batch"]["max_mean_gap"] < 1e-8
    for arm in ("frozen", "online"):
        assert metrics["online"][arm]["trials"] == 1
        assert set(metrics["online"][arm]["median_last_lap_rmse"]) == {
            "vx_dot",
            "vy_dot",
            "yaw_acceleration",
        }


def test_the_true_model_expert_drives_the_tiny_trial(tiny_run):
    metrics = json.loads((tiny_run / "metrics.json").read_text())
    assert metrics["driving"]["true"]["free"]["successes"] == 1
    assert metrics["driving"]["true"]["obstacle"]["smallest_closest_approach_m"] > 0.65


def test_bad_config_names_the_field():
    with pytest.raises(ValueError, match="laps"):
        drive_expert.DriveExpertConfig(laps=0.0).validate()
    with pytest.raises(ValueError, match="trials"):
        drive_expert.DriveExpertConfig(trials=0).validate()


def test_the_driving_guide_lists_every_file_the_driving_task_needed():
    from pathlib import Path

    root = Path(__file__).resolve().parents[3]
    guide = (root / "docs" / "driving.md").read_text()
    for path in DRIVING_FILES:
        assert (root / path).is_file(), path
        assert f"`{path}`" in guide, path
