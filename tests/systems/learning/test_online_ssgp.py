"""The online SSGP learner: after n ticks its posterior is the batch posterior on the fit's data
plus the n samples it saw, it skips non-finite samples, and the expert takes its vector."""

import copy

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from systems.learning.online_ssgp import OnlineSsgpLearner
from systems.learning.ssgp import SsgpConfig
from systems.plants.bicycle import BicycleParams, body_accelerations
from systems.plants.ssgp_bicycle import SsgpBicycleModel, learning_inputs

PERIOD = 0.02
PARAMETERS = BicycleParams().as_vector()


@pytest.fixture(scope="module")
def fitted(bicycle_samples):
    inputs, accelerations = bicycle_samples(300, 0)
    model = SsgpBicycleModel(SsgpConfig(frequencies=20, fit_iterations=10))
    outputs = accelerations + 0.02 * np.random.default_rng(1).standard_normal((300, 3))
    model.fit(inputs, outputs)
    return model, inputs, outputs


def _run(learner, states, controls):
    """Ticks ``learner`` once per row, the row's state and control fixed at its tick."""
    context = learner.CreateDefaultContext()
    simulator = Simulator(learner, context)
    for k, (state, control) in enumerate(zip(states, controls, strict=True)):
        learner.get_state_input_port().FixValue(context, state)
        learner.get_control_input_port().FixValue(context, control)
        simulator.AdvanceTo((k + 0.5) * PERIOD)
    return context


def _drive(count, seed):
    """States and controls of a drive: the velocities follow the bicycle's accelerations under
    random commands (a little noise on top), the pose is irrelevant to the learner."""
    rng = np.random.default_rng(seed)
    controls = np.column_stack([rng.uniform(-0.5, 0.5, count), rng.uniform(0.0, 0.3, count)])
    states = np.zeros((count, 6))
    states[0, 3] = 5.0
    for k in range(1, count):
        velocity = states[k - 1, 3:6]
        rates = body_accelerations(velocity[:, None], controls[k][:, None], PARAMETERS)[:, 0]
        states[k, 3:6] = velocity + PERIOD * rates + 1e-3 * rng.standard_normal(3)
    return states, controls


def test_online_updates_equal_a_batch_refit_on_every_sample(fitted):
    model, inputs, outputs = fitted
    learner = OnlineSsgpLearner(model, PERIOD)
    states, controls = _drive(60, 2)
    context = _run(learner, states, controls)
    assert learner.samples_added(context) == 59
    # tick k's sample: the state at k - 1 with the control held over (k - 1, k]
    new_inputs = learning_inputs(states[:-1], controls[1:])
    new_outputs = np.diff(states[:, 3:6], axis=0) / PERIOD
    batch = copy.deepcopy(model)
    for k, process in enumerate(batch.processes):
        process.condition(
            np.vstack([inputs, new_inputs]), np.concatenate([outputs[:, k], new_outputs[:, k]])
        )
    batch.refresh()
    online = learner.get_model_parameters_output_port().Eval(context)
    assert np.max(np.abs(online - batch.default_parameters())) < 1e-8
    assert np.max(np.abs(online - model.default_parameters())) > 1e-3  # it did learn
    # the learner's copy is its own: the model handed in is unchanged
    np.testing.assert_array_equal(learner.model.default_parameters(), model.default_parameters())


def test_a_non_finite_sample_is_skipped(fitted):
    model, _, _ = fitted
    learner = OnlineSsgpLearner(model, PERIOD)
    states, controls = _drive(6, 3)
    states[2, 4] = np.nan  # tick 2's state: no sample at 2, and none at 3 (no finite previous)
    controls[4, 0] = np.inf  # tick 4's control: no sample at 4
    context = _run(learner, states, controls)
    # ticks 0, 3 and 5 have no finite previous tick, 2 and 4 are not finite: tick 1 alone
    assert learner.samples_added(context) == 1
    assert np.all(np.isfinite(learner.get_model_parameters_output_port().Eval(context)))


def test_the_expert_plans_on_the_vector_at_its_input_and_holds_on_a_non_finite_one(fitted):
    from diagrams.tasks.driving import DrivingTask

    model, _, _ = fitted
    expert = DrivingTask().make_expert(model)
    context = expert.CreateDefaultContext()
    expert.get_input_port(0).FixValue(context, [0.0, -6.155, 0.0, 5.0, 0.0, 0.0])
    expert.get_model_parameters_input_port().FixValue(context, model.default_parameters())
    Simulator(expert, context).AdvanceTo(0.01)
    assert expert.solve_statistics()["solves"] == 1
    bad = model.default_parameters()
    bad[5] = np.nan
    expert.get_model_parameters_input_port().FixValue(context, bad)
    control = context.get_discrete_state(0).value().copy()
    simulator = Simulator(expert, context)
    simulator.AdvanceTo(0.03)
    assert expert.solve_statistics()["nonfinite_model_ticks"] >= 1
    np.testing.assert_array_equal(context.get_discrete_state(0).value(), control)
