"""The boxes of each loop a switching rule can run in (``diagrams.algorithms.rules.LOOPS``).

A job builds one hybrid loop per loop kind its rules need; ``loop_boxes`` gives the signal box
between the policy and the switch (``None``: the switch reads the policy's uncertainty) and the
switch's settings (with the study's hand-back where the loop hands control back):

* ``policy``: the policy's uncertainty, latched (the paper's switch);
* ``surprise``: the policy's uncertainty combined with the expert model's one-step surprise
  (``systems.model_surprise``), latched;
* ``forecast``: the risk of the learner's forecast in its residual tube
  (``systems.recoverability``), with the hand-back;
* ``point_forecast``: the same forecast without the tube (model predictive shielding);
* ``learned_risk``, ``discrepancy``, ``discrepancy_immediate``: a classifier trained on the
  job's rollouts (``systems.learned_risk``: ThriftyDAgger's risk, the discrepancy classifier of
  LazyDAgger and SafeDAgger), with the study's hand-back, or SafeDAgger's at once.
"""

import dataclasses
from pathlib import Path

import numpy as np
from torch import nn

from diagrams.algorithms.deployable_config import DeployableConfig
from diagrams.algorithms.learned_risk import load_signal
from diagrams.algorithms.rules import LOOPS
from diagrams.tasks.base import Task
from systems.learned_risk import LearnedRiskSignal
from systems.learning.mean_network import MeanNetwork
from systems.model_surprise import ModelSurpriseSignal
from systems.recoverability import ForecastConfig, RecoverabilityMonitor
from systems.switch import HandBackConfig, SwitchConfig

HAND_BACK_LOOPS = ("forecast", "point_forecast", "learned_risk", "discrepancy")
"""The loops whose switch hands control back as the study's hand-back says."""

IMMEDIATE_HAND_BACK = HandBackConfig(margin=1.0, dwell=0.0)
"""SafeDAgger's: control returns at the first tick the signal is back at the threshold."""

LEARNED_LOOPS = ("learned_risk", "discrepancy", "discrepancy_immediate")
"""The loops whose signal is a classifier trained on the job's rollouts."""

SIGNAL_FILES = {"discrepancy_immediate": "discrepancy"}
"""Loops that read another loop's classifier."""


def forecast_config(task: Task, config: DeployableConfig, tube: bool) -> ForecastConfig:
    """The study's forecast settings, with the task's limits where the config names none."""
    forecast = dataclasses.replace(config.forecast, tube=tube)
    if not forecast.path_limits and not forecast.terminal_limits:
        if not hasattr(task, "forecast_limits"):
            raise ValueError(
                f"the {task.name} task has no forecast_limits; set DeployableConfig.forecast's "
                "path_limits and terminal_limits"
            )
        path, terminal = task.forecast_limits()
        forecast = dataclasses.replace(forecast, path_limits=path, terminal_limits=terminal)
    return forecast


def loop_boxes(
    task: Task,
    config: DeployableConfig,
    loop: str,
    network: nn.Module,
    switch: SwitchConfig,
    period: float,
    artifacts: Path | None = None,
):
    """``(signal box or None, switch settings)`` of ``loop`` around the trained ``network``;
    the learned signals' loops read their classifier from ``artifacts`` (the job's output
    folder, where their rule saved it: ``learned_signal_path``).

    Raises:
        ValueError: ``loop`` is not a loop kind, or a learned signal's loop has no folder.
    """
    if loop not in LOOPS:
        raise ValueError(f"loop {loop!r} is none of {sorted(LOOPS)}")
    if loop in HAND_BACK_LOOPS:
        switch = dataclasses.replace(switch, hand_back=config.hand_back)
    if loop == "discrepancy_immediate":
        switch = dataclasses.replace(switch, hand_back=IMMEDIATE_HAND_BACK)
    if loop == "surprise":
        if config.signal is None:
            return None, switch
        return ModelSurpriseSignal(task.expert_model(), period, config.signal), switch
    if loop in ("forecast", "point_forecast"):
        forecast = forecast_config(task, config, tube=loop == "forecast")
        monitor = RecoverabilityMonitor(
            task.expert_model(),
            MeanNetwork.from_model(network),
            period,
            forecast,
            switch.force_limit,
        )
        return monitor, switch
    if loop in LEARNED_LOOPS:
        if artifacts is None:
            raise ValueError(f"the {loop!r} loop reads its classifier from the job's folder")
        classifier, levels = load_signal(learned_signal_path(artifacts, loop))
        model = task.expert_model()
        box = LearnedRiskSignal(
            classifier, model.num_states, model.num_controls, model.angle_indices, **levels
        )
        return box, switch
    return None, switch


def learned_signal_path(artifacts: Path, loop: str) -> Path:
    """Where a learned signal's rule saves its classifier and levels."""
    return Path(artifacts) / f"signal_{SIGNAL_FILES.get(loop, loop)}.npz"


def point_risks(
    task: Task,
    config: DeployableConfig,
    network: nn.Module,
    states: np.ndarray,
    period: float,
    force_limit: float,
    count: int = 1000,
) -> np.ndarray:
    """The point forecast's risk (path limits only) from up to ``count`` of ``states`` (evenly
    spaced), with the nominal model: what the switch compares on familiar states, whose
    quantiles start CEM for the forecast loops."""
    forecast = dataclasses.replace(forecast_config(task, config, tube=False), terminal_limits=[])
    monitor = RecoverabilityMonitor(
        task.expert_model(), MeanNetwork.from_model(network), period, forecast, force_limit
    )
    context = monitor.CreateDefaultContext()
    states = np.asarray(states, dtype=float)
    chosen = states[np.linspace(0, len(states) - 1, min(count, len(states))).astype(int)]
    return np.array([monitor.point_risk(context, state) for state in chosen])
