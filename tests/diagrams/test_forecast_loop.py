"""The deployable study's forecast loop: the forecast plans with the model the expert plans
with (told or identified), and the switch, armed from t = 0, never reads ``t'``."""

import numpy as np
import pytest
import torch

from diagrams.algorithms.rules import rule
from diagrams.disturbances import PlantParameterChange
from diagrams.experiments.cartpole_state import CartPoleStateConfig, assemble_rollout
from diagrams.runtime.pool import RolloutSpec, run_spec
from systems.learning import BayesianMLP
from systems.recoverability import RecoverabilityMonitor


def _network():
    torch.manual_seed(3)
    return BayesianMLP(5, 1, hidden_sizes=(16, 16)).eval()


def _told_loop():
    config = CartPoleStateConfig()
    config.validate()
    return assemble_rollout(config, _network(), "forecast")


@pytest.mark.parametrize("deployable", [False, True])
def test_the_forecast_reads_the_parameters_the_expert_plans_with(deployable):
    config = CartPoleStateConfig()
    config.validate()
    rollout = assemble_rollout(config, _network(), "forecast", deployable=deployable)
    loop = rollout.loop
    assert isinstance(loop.signal, RecoverabilityMonitor)
    context = loop.diagram.CreateDefaultContext()
    monitor_context = loop.signal.GetMyContextFromRoot(context)
    expert_context = loop.expert.GetMyContextFromRoot(context)
    if not deployable:  # the paper's told expert: a disturbance sets its model at t'
        PlantParameterChange(0.5, {"cart_mass": 0.1}, expert_knows=True).apply(loop, context)
        told = loop.expert.get_model_parameters(expert_context)
        assert told[0] == 0.1
        np.testing.assert_array_equal(loop.signal.planning_parameters(monitor_context), told)
    else:  # the adaptive expert plans with its identifier's estimate
        estimate = loop.expert.estimate(context)
        np.testing.assert_array_equal(loop.signal.planning_parameters(monitor_context), estimate)
    assert loop.signal.get_model_parameters_input_port().HasValue(monitor_context)


def test_the_deployable_switch_never_reads_t_prime():
    for name in ("deployable", "mixture_cem", "shielding"):
        calibration = rule(name).calibrate(_inputs())
        assert calibration.armed_from_start, name
    rollout = _told_loop()
    traces = []
    for window in ((0.2, 0.3), (1.5, 1.6)):  # the same draws but t' (uniform in the window)
        spec = RolloutSpec(0.3, (5, 6, 7), None, window, 2.0, armed_from_start=True)
        result, disturbance = run_spec(rollout, spec)
        traces.append((result.logs["mode"], result.logs["state"], disturbance.time))
    (mode_a, state_a, time_a), (mode_b, state_b, time_b) = traces
    assert time_a != time_b
    assert mode_a.max() == 1.0  # the switch acts in both ...
    np.testing.assert_array_equal(mode_a, mode_b)  # ... the same way whenever t' comes
    np.testing.assert_array_equal(state_a, state_b)


def _inputs():
    from diagrams.algorithms.deployable_config import DeployableConfig
    from diagrams.algorithms.rules import RuleInputs

    class _Context:
        heldout_signal = np.ones(10)

    certification = {"chosen_threshold": 0.8, "falls_back": False}
    return RuleInputs(DeployableConfig(), _Context(), 1.0, certification)
