"""The main job's tiny run, shared by the tests that read it."""

import pytest


@pytest.fixture(scope="session")
def tiny_state_run(tmp_path_factory):
    """``(output folder, arguments)`` of the main job's tiny config, run once with the local
    process backend and one worker."""
    from diagrams.experiments import cartpole_state

    output = tmp_path_factory.mktemp("state") / "tiny"
    arguments = ["--config_name", "tiny", "--output", str(output), "--quiet"]
    cartpole_state.main(arguments)
    return output, arguments
