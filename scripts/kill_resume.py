"""Kill -9 at chosen moments of a job, resume, and compare ``metrics.json`` byte for byte.

Runs the job from nothing twice (a warm-up that compiles the kernels, then the reference), then
for each of ``--kills`` moments spread over 90 % of the reference's wall time (with a seeded
jitter) starts the job in a fresh folder, sends
SIGKILL at that moment, notes which stage was running (from the files present), reruns the
job in the same folder to the end and compares its ``metrics.json`` with the reference's. Also
counts the atomic writer's temporary files (``.<name>.*``) left behind. Writes a JSON report::

    python scripts/kill_resume.py --job cartpole_state --config_name tiny --kills 10 \
        --output results/kill_resume.json
"""

import argparse
import hashlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from diagrams.runtime.outputs import write_json


def _command(job: str, config_name: str, output: Path) -> list[str]:
    module = f"diagrams.experiments.{job}"
    return [sys.executable, "-m", module, "--config_name", config_name, "--output", str(output)]


def _sha(path: Path) -> str | None:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.exists() else None


def stage_of(folder: Path) -> str:
    """The stage a cart-pole threshold job was in, from the files it had written."""
    names = {p.name for p in folder.iterdir()} if folder.exists() else set()
    if "policy.pt" not in names:
        return "demonstrations" if "demonstrations.npz" not in names else "training"
    states = sum(n.startswith("cem_mass_") and n.endswith(".json") for n in names)
    figures = sum(n.startswith("cem_mass_") and n.endswith(".png") for n in names)
    if states == 0:
        return "learner-alone evaluation"
    if states > figures:
        return f"scenario {states}: CEM or its evaluation"
    return "deployable study" if "cem_deployable.json" in names else "after the scenarios"


def temporaries(folder: Path) -> list[str]:
    """The atomic writer's temporary files (``.<name>.<random>``) under ``folder``."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob(".*") if p.is_file())


def _run(command: list[str], kill_after: float | None) -> tuple[float, bool]:
    started = time.perf_counter()
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if kill_after is None:
        process.wait()
        return time.perf_counter() - started, False
    try:
        process.wait(timeout=kill_after)
        return time.perf_counter() - started, False  # finished before the moment
    except subprocess.TimeoutExpired:
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
        return time.perf_counter() - started, True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--job", default="cartpole_state")
    parser.add_argument("--config_name", default="tiny")
    parser.add_argument("--kills", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=Path("results/kill_resume.json"))
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as scratch:
        # Twice: the first run in a fresh clone also compiles and caches the numba kernels, so
        # the second's wall time is what the killed runs take.
        for name in ("warm-up", "reference"):
            folder = Path(scratch) / name
            wall, _ = _run(_command(args.job, args.config_name, folder), None)
        reference = _sha(folder / "metrics.json")
        if reference != _sha(Path(scratch) / "warm-up" / "metrics.json"):
            raise SystemExit("the warm-up and the reference runs disagree: not deterministic")
        trials = []
        for k in range(args.kills):
            moment = 0.9 * wall * (k + rng.uniform(0.1, 0.9)) / args.kills
            folder = Path(scratch) / f"kill_{k}"
            command = _command(args.job, args.config_name, folder)
            _, killed = _run(command, moment)
            stage, left = stage_of(folder), temporaries(folder)
            _run(command, None)
            sha = _sha(folder / "metrics.json")
            trials.append({
                "moment_s": moment, "killed": killed, "stage": stage,
                "temporaries_after_kill": left, "temporaries_after_resume": temporaries(folder),
                "identical": sha == reference,
            })  # fmt: skip
            print(json.dumps(trials[-1]), flush=True)
    report = {
        "job": args.job,
        "config_name": args.config_name,
        "reference_seconds": wall,
        "reference_sha256": reference,
        "killed": sum(t["killed"] for t in trials),
        "identical": sum(t["identical"] for t in trials),
        "trials": trials,
    }
    write_json(args.output, report)
    print(f"{report['identical']} of {len(trials)} resumed runs byte-identical")


if __name__ == "__main__":
    main()
