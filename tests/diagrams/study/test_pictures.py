"""``--graphviz``: a job writes its loop's Graphviz (and SVG where dot exists) and exits; a job
without a loop picture refuses the option."""

import shutil

import pytest

from diagrams.experiments import cartpole_state, drive_expert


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


def test_a_job_without_a_loop_picture_says_so(tmp_path):
    with pytest.raises(SystemExit, match="drive_expert"):
        drive_expert.main(["--graphviz", str(tmp_path / "x.dot")])
