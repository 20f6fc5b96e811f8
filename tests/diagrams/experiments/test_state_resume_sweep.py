"""The main job sweeps a killed writer's temporaries when it resumes in an output folder."""

import json
import os
import shutil
import tempfile

import pytest


def _plant_temporary(folder, name: str):
    """A file named as ``systems.atomic.atomic_path`` names its temporaries (``mkstemp`` with
    prefix ``.<name>.`` beside the destination), left behind as a ``kill -9`` would."""
    handle, path = tempfile.mkstemp(prefix=f".{name}.", dir=folder)
    os.write(handle, b"half a file")
    os.close(handle)
    return path


@pytest.mark.slow
def test_resuming_the_main_job_removes_a_killed_writers_temporaries(tiny_state_run, tmp_path):
    """A copy of the tiny run's output folder with two temporaries planted (one beside
    ``metrics.json``, one beside ``policy.pt``): rerunning the job there resumes from its
    checkpoints, removes both, and writes the same metrics."""
    from diagrams.experiments import cartpole_state

    reference, arguments = tiny_state_run
    output = tmp_path / "resumed"
    shutil.copytree(reference, output)
    planted = [_plant_temporary(output, "metrics.json"), _plant_temporary(output, "policy.pt")]
    assert all(os.path.exists(path) for path in planted)
    index = arguments.index("--output")
    resumed = [*arguments[: index + 1], str(output), *arguments[index + 2 :]]
    cartpole_state.main(resumed)
    assert not any(os.path.exists(path) for path in planted)
    before = json.loads((reference / "metrics.json").read_text())
    after = json.loads((output / "metrics.json").read_text())
    assert json.dumps(after, sort_keys=True) == json.dumps(before, sort_keys=True)
