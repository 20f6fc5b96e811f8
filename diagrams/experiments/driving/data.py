"""Driving data for the learned model, and the models it is compared with.

``collect_driving_data`` drives the oval with the expert on the true bicycle while
``ControlExcitation`` adds smooth random steering offsets, and returns what a logged run gives
a system-identification step: the GP inputs ``z_k = [vx, vy, yaw_rate, steering, throttle]``
at each control tick and the accelerations ``(v_{k+1} - v_k) / dt`` over the tick (forward
differences of the logged body velocities, the control held over the tick, plus the sensors'
noise), i.e. what the expert's Euler model must predict. ``identification_metrics`` fits the
SSGP and two baselines (linear regression on ``[z, 1]``, and the bicycle with hand-tuned,
mis-set tyre constants) and
reports their held-out RMSE, the SSGP's held-out log likelihood before and after the
marginal-likelihood fit, and how far its incremental update is from a batch refit.
"""

import dataclasses

import numpy as np
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput
from tqdm import tqdm

from diagrams.tasks.driving import CONTROL_PERIOD, DrivingTask
from systems.control.excitation import ControlExcitation
from systems.learning.ssgp import SparseSpectrumGP, SsgpConfig
from systems.plants.bicycle import BicycleParams, body_accelerations
from systems.plants.ssgp_bicycle import OUTPUT_NAMES, SsgpBicycleModel, learning_inputs
from systems.validation import check_count, check_non_negative, check_positive


@dataclasses.dataclass
class DrivingDataConfig:
    """The identification runs.

    Attributes:
        runs: Runs from seeded starts.
        duration: Each run's length (s).
        steering_std: Stationary std of the steering offsets (command units).
        correlation_time: Their correlation time (s).
        acceleration_noise_std: Std of the noise on each logged acceleration (the sensors').
        seed: Seed of the starts, the offsets and the noise.
    """

    runs: int = 2
    duration: float = 40.0  # three laps at 5 m/s: both straights and both bends, thrice
    steering_std: float = 0.25  # about 5 degrees of wheel angle: the tyres' linear range and beyond
    correlation_time: float = 0.3  # slower than the yaw dynamics, faster than a bend
    acceleration_noise_std: float = 0.05  # an IMU's noise class (m/s^2, rad/s^2)
    seed: int = 0

    def validate(self) -> None:
        """Raises ValueError naming the bad field."""
        owner = "DrivingDataConfig"
        check_count(owner, runs=self.runs)
        check_non_negative(owner, acceleration_noise_std=self.acceleration_noise_std)
        check_positive(
            owner,
            duration=self.duration,
            steering_std=self.steering_std,
            correlation_time=self.correlation_time,
        )


def _excited_loop(task: DrivingTask, config: DrivingDataConfig, seed: int):
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem("plant", task.make_plant())
    expert = builder.AddNamedSystem("expert", task.make_expert())
    excitation = builder.AddNamedSystem(
        "excitation",
        ControlExcitation(
            2,
            [0],
            config.steering_std,
            config.correlation_time,
            CONTROL_PERIOD,
            [-1.0, -1.0],
            [1.0, 1.0],
            seed,
        ),
    )
    builder.Connect(plant.get_state_output_port(), expert.GetInputPort("state"))
    builder.Connect(expert.GetOutputPort("control"), excitation.GetInputPort("control"))
    builder.Connect(excitation.GetOutputPort("control"), plant.get_control_input_port())
    states = LogVectorOutput(plant.get_state_output_port(), builder, CONTROL_PERIOD)
    controls = LogVectorOutput(excitation.GetOutputPort("control"), builder, CONTROL_PERIOD)
    return builder.Build(), plant, expert, states, controls


def collect_driving_data(
    task: DrivingTask, config: DrivingDataConfig, stream: int = 0, progress: bool = False
) -> dict:
    """Runs ``config.runs`` excited laps; returns ``inputs (n, 5)``, ``accelerations (n, 3)``
    and the runs' ``states`` (a list of ``(T, 6)``). ``stream`` separates data sets."""
    config.validate()
    inputs, accelerations, runs = [], [], []
    for run in tqdm(range(config.runs), desc=f"driving data {stream}", disable=not progress):
        seed = int(np.random.default_rng((config.seed, stream, run)).integers(2**31))
        diagram, plant, expert, state_log, control_log = _excited_loop(task, config, seed)
        simulator = Simulator(diagram)
        ApplySimulatorConfig(task.simulator_config(), simulator)
        root = simulator.get_mutable_context()
        start = task.draw_start(np.random.default_rng(seed))
        plant.GetMyMutableContextFromRoot(root).SetContinuousState(start)
        expert.GetInputPort("enable").FixValue(expert.GetMyMutableContextFromRoot(root), [1.0])
        simulator.AdvanceTo(config.duration)
        states = state_log.FindLog(simulator.get_context()).data().T
        # The control log at t_k is published before the tick's update: shift by one sample.
        controls = control_log.FindLog(simulator.get_context()).data().T[1:]
        count = min(len(states) - 1, len(controls))
        velocity = states[: count + 1, 3:6]
        inputs.append(learning_inputs(states[:count], controls[:count]))
        noise = np.random.default_rng((seed, 1)).normal(
            0.0, config.acceleration_noise_std, (count, 3)
        )
        accelerations.append(np.diff(velocity, axis=0) / CONTROL_PERIOD + noise)
        runs.append(states)
    return {
        "inputs": np.concatenate(inputs),
        "accelerations": np.concatenate(accelerations),
        "states": runs,
    }


def mis_set_bicycle() -> BicycleParams:
    """The bicycle an engineer would hand-tune without tyre data: textbook asphalt-like tyres
    (``mu = 0.9``, equal ``B = 10``, ``C = 1.3``), 10 % heavier, the drag ignored."""
    return dataclasses.replace(
        BicycleParams(),
        friction=0.9,
        front_stiffness_factor=10.0,
        rear_stiffness_factor=10.0,
        tyre_shape_factor=1.3,
        mass=BicycleParams().mass * 1.1,
        rolling_resistance=0.0,
        aero_drag=0.0,
    )


def _rmse(predicted: np.ndarray, actual: np.ndarray) -> dict:
    errors = np.sqrt(np.mean((predicted - actual) ** 2, axis=0))
    return dict(zip(OUTPUT_NAMES, (float(e) for e in errors), strict=True))


def _baselines(train: dict, heldout: dict) -> dict:
    design = np.hstack([train["inputs"], np.ones((len(train["inputs"]), 1))])
    coefficients, *_ = np.linalg.lstsq(design, train["accelerations"], rcond=None)
    held_design = np.hstack([heldout["inputs"], np.ones((len(heldout["inputs"]), 1))])
    z = heldout["inputs"].T
    bicycle = body_accelerations(z[:3], z[3:], mis_set_bicycle().as_vector()).T
    return {
        "linear_regression": _rmse(held_design @ coefficients, heldout["accelerations"]),
        "mis_set_bicycle": _rmse(bicycle, heldout["accelerations"]),
    }


def _incremental_gap(model: SsgpBicycleModel, train: dict, heldout: dict, samples: int) -> dict:
    """How far ``samples`` rank-1 updates are from a batch refit on the same samples (the
    first output's GP, its fitted hyperparameters): the largest difference of the predictive
    means on the held-out inputs, and of the weights."""
    process = model.processes[0]
    online = SparseSpectrumGP(
        process.input_dim, dataclasses.replace(process.config, fit_iterations=0)
    )
    for name in (
        "input_mean",
        "input_scale",
        "log_lengthscales",
        "log_signal_std",
        "log_noise_std",
    ):
        setattr(online, name, getattr(process, name))
    batch = SparseSpectrumGP(process.input_dim, online.config)
    batch.__dict__.update({k: v for k, v in online.__dict__.items()})
    inputs, outputs = train["inputs"][:samples], train["accelerations"][:samples, 0]
    for row, value in zip(inputs, outputs, strict=True):
        online.update(row, value)
    batch.condition(inputs, outputs)
    probe = heldout["inputs"].T
    return {
        "samples": int(samples),
        "max_mean_gap": float(np.max(np.abs(online.mean(probe) - batch.mean(probe)))),
        "max_weight_gap": float(np.max(np.abs(online.weights - batch.weights))),
    }


def identification_metrics(
    train: dict, heldout: dict, config: SsgpConfig
) -> tuple[SsgpBicycleModel, dict]:
    """Fits the SSGP on ``train``; returns it and the held-out comparison (see the module)."""
    model = SsgpBicycleModel(config)
    fit = model.fit(train["inputs"], train["accelerations"])
    start = SsgpBicycleModel(dataclasses.replace(config, fit_iterations=0))
    start.fit(train["inputs"], train["accelerations"])
    z, actual = heldout["inputs"], heldout["accelerations"]
    metrics = {
        "samples": {"train": int(len(train["inputs"])), "heldout": int(len(z))},
        "heldout_rmse": {
            "ssgp": _rmse(model.accelerations(z.T).T, actual),
            **_baselines(train, heldout),
        },
        "heldout_log_likelihood": {
            name: {
                "initial_hyperparameters": start.processes[k].log_likelihood(z, actual[:, k]),
                "fitted": model.processes[k].log_likelihood(z, actual[:, k]),
            }
            for k, name in enumerate(OUTPUT_NAMES)
        },
        "log_marginal_likelihood_per_sample": fit,
        "incremental_vs_batch": _incremental_gap(model, train, heldout, min(400, len(z))),
    }
    return model, metrics


__all__ = [
    "DrivingDataConfig",
    "collect_driving_data",
    "identification_metrics",
    "mis_set_bicycle",
]
