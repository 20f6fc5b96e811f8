"""The project as a user installs it: a wheel (not editable) in a fresh virtual environment runs
the main job's tiny config from its shipped scenarios (package data), away from the checkout.

The fresh environment sees the dependencies already installed beside the suite (one ``.pth``
line naming their ``site-packages``; its own ``.pth`` files, the checkout's editable finder
among them, are not read from there), so nothing is downloaded and only the project comes from
the wheel.
"""

import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]


def _build_wheel(destination: Path) -> Path:
    """The project's wheel, built from a copy of its sources (no ``build/`` left in the tree)."""
    source = destination / "source"
    for name in ("systems", "diagrams"):
        ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
        shutil.copytree(ROOT / name, source / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, source / name)
    wheels = destination / "wheels"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation"]
        + ["--wheel-dir", str(wheels), str(source)],
        check=True,
        capture_output=True,
    )
    (wheel,) = wheels.glob("safe_mpc_imitation-*.whl")
    return wheel


def _fresh_environment(path: Path, wheel: Path) -> Path:
    """A new venv (without pip of its own: the suite's pip installs into it) with the wheel
    installed (no dependencies); its ``bin`` folder."""
    venv.EnvBuilder(with_pip=False).create(path)
    python = path / "bin" / "python"
    purelib = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    Path(purelib, "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    install = ["install", "--quiet", "--no-deps", "--no-index", str(wheel)]
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), *install],
        check=True,
        capture_output=True,
    )
    return path / "bin"


@pytest.mark.slow
def test_the_wheel_runs_the_main_job_tiny_config_from_its_package_data(tmp_path, tiny_state_run):
    wheel = _build_wheel(tmp_path)
    bin_folder = _fresh_environment(tmp_path / "venv", wheel)
    where = subprocess.run(
        [str(bin_folder / "python"), "-c", "import diagrams; print(diagrams.__file__)"],
        check=True,
        capture_output=True,
        text=True,
        cwd=tmp_path,
    ).stdout
    assert str(tmp_path / "venv") in where  # the wheel's package, not the checkout's
    output = tmp_path / "tiny"
    job = [str(bin_folder / "safe-mpc-cartpole-state"), "--config_name", "tiny"]
    result = subprocess.run(
        job + ["--output", str(output), "--quiet"], cwd=tmp_path, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr[-2000:]
    reference, _ = tiny_state_run
    assert (output / "metrics.json").read_bytes() == (reference / "metrics.json").read_bytes()
