"""``--graphviz``: every job writes its loop's Graphviz (and SVG where dot exists) and exits
without running."""

import contextlib
import shutil

import pytest

from diagrams.experiments import cartpole_state, drive_expert, expert_recovery, imitation, swingup


def test_the_state_job_draws_its_hybrid_loop_and_does_not_run(tmp_path):
    target = tmp_path / "loop.dot"
    cartpole_state.main(["--graphviz", str(target), "--output", str(tmp_path / "run")])
    text = target.read_text()
    assert text.startswith("digraph")
    for name in ("plant", "observation", "policy", "expert", "switch", "signal"):
        assert f"name={name}" in text, name
    assert "handover_request" in text and "learner_enable" in text
    assert not (tmp_path / "run").exists()  # the job itself did not run
    if shutil.which("dot"):
        assert (tmp_path / "loop.svg").read_text().lstrip().startswith("<?xml")


@pytest.mark.parametrize(
    "job, boxes",
    [
        (drive_expert, ("plant", "controller")),
        (expert_recovery, ("plant", "controller")),
        (swingup, ("plant", "controller")),
        (imitation, ("plant", "observation", "policy", "expert", "switch")),
    ],
    ids=lambda v: getattr(v, "__name__", "").rsplit(".", 1)[-1] or None,
)
def test_every_other_job_draws_its_loop_and_exits(job, boxes, tmp_path):
    target = tmp_path / "loop.dot"
    output = tmp_path / "run"
    arguments = ["--config_name", "tiny", "--graphviz", str(target), "--output", str(output)]
    with contextlib.suppress(SystemExit):  # the jobs without run_job exit after the picture
        job.main(arguments)
    text = target.read_text()
    assert text.startswith("digraph")
    for name in boxes:
        assert f"name={name}" in text, name
    assert not output.exists()  # the job itself did not run
