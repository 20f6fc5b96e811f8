"""DdpMpcController's tick: a warm start from the shifted plan, iterations until convergence,
restarts from candidate guesses when the model changes or the cost stalls, the time cap.

The controller's own DdpSolver is wrapped by a recorder that forwards to the real ``solve``, so
every tick runs the real DDP and the recorder sees exactly what the controller passed in.
"""

import dataclasses
import inspect

import numpy as np
import pytest

from systems.control.mpc import DdpMpcController, MpcConfig
from systems.plants.cartpole import CartPoleModel

HORIZON = 12
COLD, WARM = 7, 2  # both differ from the defaults (30, 1)


def recording_controller(config):
    mpc = DdpMpcController(CartPoleModel(), config)
    solver = mpc.solver
    original = solver.solve
    signature = inspect.signature(original)
    calls = []

    def recording_solve(*args, **kwargs):
        bound = signature.bind(*args, **kwargs)
        bound.apply_defaults()
        calls.append(
            {
                "x0": np.array(bound.arguments["x0"], dtype=float, copy=True),
                "guess": np.array(bound.arguments["initial_controls"], copy=True),
                "max_iterations": bound.arguments["max_iterations"],
                "regularization": bound.arguments["regularization"],
            }
        )
        result = original(*args, **kwargs)
        calls[-1].update(cost=result.cost, iterations=result.iterations)
        return result

    solver.solve = recording_solve
    assert mpc.solver is solver  # the controller solves through this instance
    return mpc, calls


def tick(mpc, context, time, state):
    context.SetTime(time)
    mpc.get_state_input_port().FixValue(context, np.asarray(state, dtype=float))
    context.SetDiscreteState(mpc.EvalUniquePeriodicDiscreteUpdate(context))


def config():
    return MpcConfig(
        horizon=HORIZON,
        cold_start_iterations=COLD,
        max_iterations_per_tick=WARM,
        restart_on_model_change=False,
        restart_on_stall=False,
    )


def test_first_tick_cold_starts_and_later_ticks_warm_start_from_the_shifted_plan():
    cfg = config()
    mpc, calls = recording_controller(cfg)
    context = mpc.CreateDefaultContext()
    rng = np.random.default_rng(7)
    states = [np.array([0.0, 0.0, 0.4, 0.0])]
    states += [states[0] + rng.normal(scale=0.02, size=4) for _ in range(3)]

    tick(mpc, context, 0.0, states[0])
    # The cold start: every fresh guess (no force, the sine, its mirror), the cheapest kept.
    assert len(calls) == 3
    for call, guess in zip(calls, cfg.restart_guesses(), strict=True):
        np.testing.assert_array_equal(call["x0"], states[0])
        np.testing.assert_array_equal(call["guess"], guess)
        assert call["guess"].shape == (HORIZON, 1)
        assert call["max_iterations"] == COLD
        assert call["regularization"] == cfg.ddp.regularization_initial
    cheapest = min(call["cost"] for call in calls)
    assert mpc.get_solver_state(context)["plan_cost"] == cheapest

    for k in range(1, len(states)):
        plan = mpc.get_plan(context)
        assert plan.shape == (HORIZON, 1)
        # A plan whose shift is distinguishable from itself and from the cold-start guess.
        assert not np.array_equal(plan[1:], plan[:-1])
        expected = np.concatenate([plan[1:], plan[-1:]])
        assert not np.array_equal(expected, cfg.initial_guess())

        tick(mpc, context, 0.02 * k, states[k])
        assert len(calls) == k + 3
        call = calls[-1]
        np.testing.assert_array_equal(call["x0"], states[k])
        np.testing.assert_array_equal(call["guess"], expected)
        assert call["guess"].shape == (HORIZON, 1)
        assert call["max_iterations"] == WARM
        # The held control is the new plan's first entry.
        assert mpc.get_control_output_port().Eval(context)[0] == mpc.get_plan(context)[0, 0]


def test_idle_ticks_drop_the_plan_and_the_next_solve_cold_starts():
    cfg = config()
    mpc, calls = recording_controller(cfg)
    context = mpc.CreateDefaultContext()
    state = np.array([0.0, 0.0, 0.4, 0.0])
    enable = mpc.get_enable_input_port()

    enable.FixValue(context, [1.0])
    tick(mpc, context, 0.00, state)
    tick(mpc, context, 0.02, state)
    assert [c["max_iterations"] for c in calls] == [COLD, COLD, COLD, WARM]

    enable.FixValue(context, [0.0])
    held = mpc.get_control_output_port().Eval(context)[0]
    tick(mpc, context, 0.04, state)
    assert len(calls) == 4  # idle: no solve
    assert mpc.get_control_output_port().Eval(context)[0] == held

    enable.FixValue(context, [1.0])
    tick(mpc, context, 0.06, state)
    assert len(calls) == 7
    for call, guess in zip(calls[4:], cfg.restart_guesses(), strict=True):
        np.testing.assert_array_equal(call["guess"], guess)
        assert call["max_iterations"] == COLD
        assert call["regularization"] == cfg.ddp.regularization_initial


@pytest.mark.parametrize("seed", [0, 1])
def test_two_contexts_warm_start_independently(seed):
    # The plan lives in each context's discrete state, not on the system.
    cfg = config()
    mpc, calls = recording_controller(cfg)
    rng = np.random.default_rng(seed)
    a, b = mpc.CreateDefaultContext(), mpc.CreateDefaultContext()
    xa = np.array([0.0, 0.0, 0.3, 0.0]) + rng.normal(scale=0.05, size=4)
    xb = np.array([0.1, 0.0, -0.3, 0.0]) + rng.normal(scale=0.05, size=4)
    tick(mpc, a, 0.0, xa)
    tick(mpc, b, 0.0, xb)
    plan_a = mpc.get_plan(a)
    tick(mpc, a, 0.02, xa)
    # Two cold starts of three guesses each, then a's warm tick from a's own plan.
    np.testing.assert_array_equal(calls[6]["guess"], np.concatenate([plan_a[1:], plan_a[-1:]]))
    assert calls[6]["max_iterations"] == WARM


def recovery_config(**overrides):
    return MpcConfig(horizon=HORIZON, cold_start_iterations=COLD, **overrides)


def test_a_warm_tick_iterates_until_converged_within_its_budget():
    mpc, calls = recording_controller(recovery_config(max_iterations_per_tick=6))
    context = mpc.CreateDefaultContext()
    state = np.array([0.0, 0.0, 0.4, 0.0])
    tick(mpc, context, 0.0, state)
    tick(mpc, context, 0.02, state + [0.0, 0.3, 0.2, -0.5])  # a kick: more than one iteration
    assert calls[3]["max_iterations"] == 6  # after the cold start's three guesses
    assert 1 < calls[3]["iterations"] <= 6
    for k in range(2, 30):
        tick(mpc, context, 0.02 * k, state * 0.0)  # at rest upright: the plan converges
    assert calls[-1]["iterations"] < 6
    assert mpc.statistics.iterations[-1] == calls[-1]["iterations"]


def test_a_model_change_restarts_from_the_candidates_and_keeps_the_cheapest():
    cfg = recovery_config(restart_iterations=4)
    mpc, calls = recording_controller(cfg)
    context = mpc.CreateDefaultContext()
    state = np.array([0.0, 0.0, 0.4, 0.0])
    tick(mpc, context, 0.0, state)
    tick(mpc, context, 0.02, state)
    assert len(calls) == 3 + 1 and mpc.statistics.restarts == 0
    plan = mpc.get_plan(context)
    mpc.set_model_parameters(context, cart_mass=0.2)
    tick(mpc, context, 0.04, state)
    restart = calls[4:]
    assert mpc.statistics.restarts == 1
    assert len(restart) == 4
    np.testing.assert_array_equal(restart[0]["guess"], np.concatenate([plan[1:], plan[-1:]]))
    np.testing.assert_array_equal(restart[1]["guess"], np.zeros((HORIZON, 1)))
    np.testing.assert_array_equal(restart[2]["guess"], cfg.initial_guess())
    np.testing.assert_array_equal(restart[3]["guess"], -cfg.initial_guess())
    assert all(call["max_iterations"] == 4 for call in restart)
    best = min(call["cost"] for call in restart)
    assert mpc.get_solver_state(context)["plan_cost"] == best  # the kept plan is the cheapest
    tick(mpc, context, 0.06, state)  # the plan now matches the model: a warm tick again
    assert len(calls) == 9 and calls[8]["max_iterations"] == cfg.max_iterations_per_tick


def test_without_restarts_a_model_change_is_one_warm_tick():
    mpc, calls = recording_controller(recovery_config(restart_on_model_change=False))
    context = mpc.CreateDefaultContext()
    state = np.array([0.0, 0.0, 0.4, 0.0])
    tick(mpc, context, 0.0, state)
    mpc.set_model_parameters(context, cart_mass=0.2)
    tick(mpc, context, 0.02, state)
    assert len(calls) == 3 + 1 and mpc.statistics.restarts == 0


def test_a_cost_that_keeps_rising_restarts_after_stall_ticks():
    mpc, calls = recording_controller(recovery_config(stall_ticks=3, stall_rise=0.01))
    context = mpc.CreateDefaultContext()
    tick(mpc, context, 0.0, np.zeros(4))
    for k, angle in enumerate([0.2, 0.4, 0.6], start=1):  # pushed further from upright: costlier
        tick(mpc, context, 0.02 * k, np.array([0.0, 0.0, angle, 0.0]))
    assert mpc.statistics.restarts == 0
    assert mpc.get_solver_state(context)["rising_ticks"] == 3  # three rising ticks in a row
    tick(mpc, context, 0.08, np.array([0.0, 0.0, 0.6, 0.0]))
    assert mpc.statistics.restarts == 1
    assert len(calls) == 3 + 3 + 4  # cold start, three warm ticks, the restart
    assert mpc.get_solver_state(context)["rising_ticks"] == 0  # a restart starts the count again


def test_the_time_cap_stops_iterating_and_is_counted():
    mpc, calls = recording_controller(recovery_config(tick_time_cap=1e-9))
    context = mpc.CreateDefaultContext()
    tick(mpc, context, 0.0, np.array([0.0, 0.0, 0.4, 0.0]))
    assert calls[0]["iterations"] == 1  # the first iteration always runs
    assert mpc.statistics.time_cap_hits == 1


@pytest.mark.parametrize("cart_mass", [1.0, 0.1])
def test_a_cold_start_at_the_upright_equilibrium_holds_the_pole(cart_mass):
    """The hand-over case: the expert takes over a balanced pole with a changed plant. From the
    swing-up sine alone, a 0.1 kg cart's plan turned the pole a full circle."""
    from diagrams.builders import MakeClosedLoopDiagram
    from diagrams.tasks.cartpole import CartPoleTask

    task = CartPoleTask()
    expert = DdpMpcController(task.expert_model(), MpcConfig())
    loop = MakeClosedLoopDiagram(task, expert)
    start = np.array([0.0, 0.0, 0.02, 0.0])
    simulator = loop.create_simulator(start, plant_parameters={"cart_mass": cart_mass})
    context = expert.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    expert.set_model_parameters(context, cart_mass=cart_mass)
    simulator.AdvanceTo(1.0)
    theta = loop.logs(simulator.get_context())["state"][:, 2]
    assert np.max(np.abs(theta)) < 0.1


def test_the_push_guesses_serve_hand_overs_not_the_first_tick():
    cfg = dataclasses.replace(config(), catch_guess_ticks=2)
    mpc, calls = recording_controller(cfg)
    context = mpc.CreateDefaultContext()
    state = np.array([0.0, 0.0, 0.4, 0.0])
    enable = mpc.get_enable_input_port()
    enable.FixValue(context, [1.0])
    tick(mpc, context, 0.00, state)  # the run's first tick: the three cold-start guesses
    assert len(calls) == 3
    for call, guess in zip(calls, cfg.cold_start_guesses(), strict=True):
        np.testing.assert_array_equal(call["guess"], guess)
    enable.FixValue(context, [0.0])
    tick(mpc, context, 0.02, state)
    enable.FixValue(context, [1.0])
    tick(mpc, context, 0.04, state)  # the hand-over: those and a 2-tick push either way
    pushes = [call["guess"] for call in calls[3:]]
    assert len(pushes) == 5
    for sign, guess in zip((1.0, -1.0), pushes[3:], strict=True):
        expected = np.zeros((HORIZON, 1))
        expected[:2] = sign * cfg.force_limit
        np.testing.assert_array_equal(guess, expected)
