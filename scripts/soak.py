"""Soak: many rollouts through one pool, the resident memory of every process sampled.

Builds the main job's tiny loop around an untrained network of its architecture (memory does not
depend on the weights), then maps ``--rollouts`` distinct seeded specs (a cart-mass change at
``t'``, a threshold that hands over in some and not in others, so the learner, the switch and
the expert's DDP all run) in chunks through one ``RolloutPool``, and after each chunk records
the resident set size (``VmRSS``) of the driver and of each worker. The driver keeps every
outcome (``RolloutPool`` reuses the outcomes of equal specs), so its memory grows by the size
of the outcomes; the workers' must not grow. Writes a JSON report::

    python scripts/soak.py --rollouts 20000 --workers 2 --output results/soak.json

The bound checked: the workers' total RSS after the last chunk exceeds that after the first
chunk by less than ``--bound_mb``.
"""

import argparse
import functools
import json
import math
import multiprocessing
import os
import tempfile
import time
from pathlib import Path

from pydrake.common.yaml import yaml_dump_typed

from diagrams.disturbances import parameter_change
from diagrams.experiments.cartpole_state import CartPoleStateConfig, build_rollout
from diagrams.runtime.cli import load_config, scenarios_file
from diagrams.runtime.outputs import write_json
from diagrams.runtime.pool import RolloutPool, RolloutSpec
from systems.learning import BayesianMLP, save_checkpoint


def resident_mb(pid: int) -> float:
    """``VmRSS`` of process ``pid`` in MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return math.nan


def _specs(first: int, count: int) -> list[RolloutSpec]:
    change = parameter_change("cart_mass", 0.3, True)
    # Even rollouts hand over at t' (threshold 0: the expert's DDP runs), odd ones never do.
    return [
        RolloutSpec(threshold=0.0 if k % 2 == 0 else math.inf, seed_words=(4242, k),
                    disturbance=change, disturbance_time_range=(0.2, 0.4), duration=0.6)
        for k in range(first, first + count)
    ]  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=20_000)
    parser.add_argument("--chunk", type=int, default=1_000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--bound_mb", type=float, default=50.0)
    parser.add_argument("--output", type=Path, default=Path("results/soak.json"))
    args = parser.parse_args()
    config = load_config(CartPoleStateConfig, scenarios_file("cartpole_state"), "tiny")
    config.validate()
    hidden = tuple(config.imitation.network.hidden_sizes)
    with tempfile.TemporaryDirectory() as folder:
        checkpoint = Path(folder) / "policy.pt"
        save_checkpoint(checkpoint, BayesianMLP(5, 1, hidden_sizes=hidden).eval())
        factory = functools.partial(build_rollout, str(checkpoint), yaml_dump_typed(config))
        samples, handovers, started = [], 0, time.perf_counter()
        with RolloutPool(factory, args.workers) as pool:
            for first in range(0, args.rollouts, args.chunk):
                outcomes = pool.map(_specs(first, min(args.chunk, args.rollouts - first)))
                handovers += sum(not math.isnan(o.handover_delay) for o in outcomes)
                workers = [p.pid for p in multiprocessing.active_children()]
                samples.append({
                    "rollouts": first + len(outcomes),
                    "driver_mb": resident_mb(os.getpid()),
                    "workers_mb": [resident_mb(pid) for pid in workers],
                    "seconds": time.perf_counter() - started,
                })  # fmt: skip
                print(json.dumps(samples[-1]), flush=True)
    growth = sum(samples[-1]["workers_mb"]) - sum(samples[0]["workers_mb"])
    report = {
        "rollouts": args.rollouts,
        "workers": args.workers,
        "handovers": handovers,
        "workers_growth_mb_after_first_chunk": growth,
        "driver_growth_mb_after_first_chunk": samples[-1]["driver_mb"] - samples[0]["driver_mb"],
        "bound_mb": args.bound_mb,
        "within_bound": growth < args.bound_mb,
        "samples": samples,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.output, report)
    print(f"workers' growth {growth:.1f} MiB (bound {args.bound_mb} MiB)")


if __name__ == "__main__":
    main()
