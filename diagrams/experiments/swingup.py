"""The expert swing-up experiment: MPC-DDP from the hanging position under a Drake Simulator.

Writes ``metrics.json`` (success, final state, time to upright, force range, MPC solve times),
``swingup.png`` (x, theta and force against time), ``report.md`` and, if Meshcat can start, a
standalone ``swingup_meshcat.html`` replay into its output folder.

Run ``safe-mpc-swingup [--config_name tiny] [--config_text YAML] [--output DIR]``.
"""

import dataclasses
import logging
import math
import time
from pathlib import Path

import numpy as np
from pydrake.common.yaml import yaml_dump_typed
from pydrake.systems.analysis import SimulatorConfig

from diagrams.builders import MakeClosedLoopDiagram
from diagrams.loop_settings import share_loop_settings
from diagrams.runtime.cli import experiment_cli
from diagrams.runtime.outputs import save_figure, write_json, write_text
from diagrams.tasks.cartpole import CartPoleTask, gym_simulator_config, is_success, wrap_angle
from systems.control.mpc import DdpMpcController, MpcConfig
from systems.plants.cartpole import CartPoleParams
from systems.validation import check_config_tree, check_positive

_LOG = logging.getLogger(__name__)


@dataclasses.dataclass
class SwingUpConfig:
    """The swing-up experiment.

    Attributes:
        output_dir: Where the outputs go (created).
        duration: Simulated seconds.
        initial_state: ``[x, xdot, theta, thetadot]`` at t = 0.
        upright_tolerance: ``|theta|`` (rad, wrapped) that counts as "swung up".
        control_period: The loop's period (s), the expert's (its ``period`` is set from it).
        mpc: The expert's settings.
        plant: The true plant's parameters; its ``force_limit`` bounds the expert's plan.
        simulator: Drake's integrator settings (Gym's explicit Euler at 0.02 s).
        meshcat_html: Save a standalone Meshcat replay (skipped if Meshcat cannot start).
    """

    output_dir: str = "results/swingup"  # everything this run writes goes here
    duration: float = 8.0  # the closed-loop test's horizon: swing-up (~2 s) plus holding
    initial_state: list[float] = dataclasses.field(
        default_factory=lambda: [0.0, 0.0, math.pi, 0.0]
    )  # hanging straight down, at rest
    upright_tolerance: float = 0.1  # rad: the DDP offline check's threshold
    control_period: float = 0.02  # 50 Hz: the paper's 40-60 Hz band, and Gym's tau
    mpc: MpcConfig = dataclasses.field(default_factory=MpcConfig)
    plant: CartPoleParams = dataclasses.field(default_factory=CartPoleParams)
    simulator: SimulatorConfig = dataclasses.field(default_factory=gym_simulator_config)
    meshcat_html: bool = True  # a replay a reader can open in any browser

    def validate(self) -> None:
        """Writes the loop's period and force limit into the expert's settings, then raises
        ValueError naming the first bad field."""
        owner = "SwingUpConfig"
        check_positive(owner, control_period=self.control_period)
        check_positive(owner, upright_tolerance=self.upright_tolerance)
        check_config_tree(self, owner)
        state = self.initial_state
        if len(state) != 4 or not all(math.isfinite(v) for v in state):
            raise ValueError(f"{owner}.initial_state must be 4 finite values, got {state}")
        share_loop_settings(
            self,
            "SwingUpConfig",
            {"control_period": ["mpc.period"], "plant.force_limit": ["mpc.force_limit"]},
        )
        check_positive("SwingUpConfig", duration=self.duration)
        self.mpc.validate()
        self.plant.validate()


def _make_meshcat():
    try:
        from pydrake.geometry import Meshcat

        return Meshcat()
    except Exception as error:  # Meshcat needs a free local port; the replay is optional
        _LOG.warning("Meshcat unavailable (%s); no HTML replay", error)
        return None


def loop_picture(config: SwingUpConfig):
    """The expert's closed loop ``Diagram`` (``--graphviz``)."""
    config.validate()
    task = CartPoleTask(config.plant)
    controller = DdpMpcController(task.expert_model(), config.mpc)
    return MakeClosedLoopDiagram(task, controller, config.mpc.period).diagram


def run_swingup(config: SwingUpConfig) -> dict:
    """Runs the experiment and writes its outputs; returns the metrics."""
    config.validate()
    output = Path(config.output_dir)
    output.mkdir(parents=True, exist_ok=True)
    meshcat = _make_meshcat() if config.meshcat_html else None
    task = CartPoleTask(config.plant)
    controller = DdpMpcController(task.expert_model(), config.mpc)
    loop = MakeClosedLoopDiagram(task, controller, config.mpc.period, meshcat=meshcat)
    simulator = loop.create_simulator(np.asarray(config.initial_state), None, config.simulator)
    if loop.visualizer is not None:
        loop.visualizer.StartRecording()
    start = time.perf_counter()
    simulator.AdvanceTo(config.duration)
    wall = time.perf_counter() - start
    logs = loop.logs(simulator.get_context())
    states, controls, times = logs["state"], logs["control"], logs["time"]
    wrapped = wrap_angle(states[:, 2])
    upright = np.abs(wrapped) < config.upright_tolerance
    # Time from which the pole stays within the tolerance until the end.
    settled = np.flatnonzero(~upright)
    time_to_upright = (
        float(times[settled[-1] + 1]) if settled.size < upright.size and upright[-1] else None
    )
    metrics = {
        "success": is_success(states[-1]),
        "final_state": states[-1],
        "final_theta_wrapped": float(wrapped[-1]),
        "time_to_upright_s": time_to_upright,
        "max_abs_force": float(np.max(np.abs(controls))),
        "max_abs_x": float(np.max(np.abs(states[:, 0]))),
        "all_finite": bool(np.all(np.isfinite(states)) and np.all(np.isfinite(controls))),
        "simulated_s": config.duration,
        "wall_s": wall,
        "realtime_factor": config.duration / wall,
        "mpc": controller.solve_statistics(),
        "config": {"horizon": config.mpc.horizon, "period": config.mpc.period},
    }
    write_json(output / "metrics.json", metrics)
    write_text(output / "config.yaml", yaml_dump_typed(config))
    _plot(times, states, controls, config, output / "swingup.png")
    html_note = ""
    if loop.visualizer is not None and meshcat is not None:
        loop.visualizer.StopRecording()
        loop.visualizer.PublishRecording()
        write_text(output / "swingup_meshcat.html", meshcat.StaticHtml())
        html_note = "- `swingup_meshcat.html`: a Meshcat replay (open in a browser)\n"
    mpc = metrics["mpc"]
    solve_times = f"{mpc['median_ms']:.2f} / {mpc['p90_ms']:.2f} / {mpc['max_ms']:.2f}"
    write_text(
        output / "report.md",
        f"""# MPC-DDP swing-up

From `{np.round(config.initial_state, 3).tolist()}`, horizon {config.mpc.horizon} at
{1 / config.mpc.period:.0f} Hz, up to {config.mpc.max_iterations_per_tick} DDP iterations per tick.

| metric | value |
|---|---|
| success (\\|x\\| < 2.4, \\|theta\\| < 15 deg at T) | {metrics["success"]} |
| time to stay within {config.upright_tolerance} rad | {time_to_upright} s |
| final state | {np.round(states[-1], 4).tolist()} |
| max \\|force\\| | {metrics["max_abs_force"]:.3f} N |
| MPC solve median / p90 / max (ms) | {solve_times} |
| simulated / wall | {config.duration:.1f} s / {wall:.2f} s |

- `swingup.png`: x, theta and force against time
{html_note}""",
    )
    return metrics


def _plot(times, states, controls, config, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    axes[0].plot(times, states[:, 0])
    axes[0].axhline(2.4, color="grey", ls=":")
    axes[0].axhline(-2.4, color="grey", ls=":")
    axes[0].set_ylabel("x [m]")
    axes[1].plot(times, np.degrees(wrap_angle(states[:, 2])))
    axes[1].axhspan(-15, 15, color="green", alpha=0.1)
    axes[1].set_ylabel("theta (wrapped) [deg]")
    axes[2].step(times[:-1], controls, where="post")
    axes[2].axhline(config.mpc.force_limit, color="grey", ls=":")
    axes[2].axhline(-config.mpc.force_limit, color="grey", ls=":")
    axes[2].set_ylabel("force [N]")
    axes[2].set_xlabel("time [s]")
    axes[0].set_title(f"MPC-DDP swing-up (N = {config.mpc.horizon}, 50 Hz)")
    save_figure(figure, path)


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    config, _ = experiment_cli(
        argv, __doc__.splitlines()[0], SwingUpConfig, "swingup", loop_picture
    )
    metrics = run_swingup(config)
    print(
        f"swing-up success={metrics['success']} time_to_upright={metrics['time_to_upright_s']} s"
        f" mpc median={metrics['mpc']['median_ms']:.2f} ms"
    )
    print(f"outputs written to {Path(config.output_dir).resolve()}")


if __name__ == "__main__":
    main()
